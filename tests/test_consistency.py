"""One test NRMSE of the model under test: compare, diagnose and add-effect print the same number,
and add-effect says when adding an effect made it rise."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from identification import add_effect as ae
from identification.compare import held_out_nrmse
from identification.dataset import write_dataset
from identification.experiments import Experiment, compile_for, predict
from twin.cli import main
from twin.model import load_spec
from twin.parameters import save_model

H = 0.005
NOISE = 1.5e-3  # rad: one ADC count of the seed's 12-bit sensors over 2 pi


def _swings(spec, *, seed=0):
    """Free swings of link 2 (link 1 held down), train and test alternating, with sensor noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 3.0, H)
    n = len(t)
    out = []
    for k, a0 in enumerate((math.pi / 4, -3 * math.pi / 4, 2.0, -1.0)):
        e = Experiment(name=f"swing_{k}", kind="free_swing", t=t, u=np.zeros((n, 1)),
                       y=np.column_stack([np.full(n, -math.pi), np.full(n, a0)]), fixed={"theta1": -math.pi},
                       split="test" if k % 2 else "train")  # fmt: skip
        (y,) = predict(compile_for(spec, e), [e])
        y[:, 1] += NOISE * rng.standard_normal(n)
        out.append(Experiment(name=e.name, kind=e.kind, t=t, u=e.u, y=y, fixed=e.fixed, split=e.split))
    return out


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    folder = tmp_path_factory.mktemp("consistency")
    write_dataset(folder / "data", _swings(load_spec()))
    save_model(load_spec(), folder / "m.xml")
    return folder


def _json(capsys, argv, code=0):
    assert main(argv) == code
    return json.loads(capsys.readouterr().out)


def test_compare_diagnose_and_add_effect_print_the_same_test_nrmse(lab, capsys):
    data, model = str(lab / "data"), str(lab / "m.xml")
    cmp = _json(capsys, ["compare", data, "--model", model, "--json"])
    diag = _json(capsys, ["diagnose", data, "--model", model, "--json", "--quiet"])
    added = _json(capsys, ["add-effect", "sensor_offset", "--joint", "theta2", "--value", "1e-4", "--no-refit",
                           "--model", model, "--data", data, "--out", str(lab / "m2.xml"), "--json", "--quiet"],
                  code=ae.EXIT_ROSE)  # fmt: skip
    expected = held_out_nrmse(load_spec(model), _load(data)).nrmse
    numbers = [
        cmp["test_nrmse"]["nrmse"],
        cmp["averages"]["test"]["nrmse"],
        diag["test_nrmse"]["nrmse"],
        added["test_nrmse"]["before"]["nrmse"],
        added["mean_nrmse"]["test"]["before"],
    ]
    assert numbers == [expected] * 5  # one definition, the same runs fitted alike: the same bits
    labels = {cmp["test_nrmse"]["label"], diag["test_nrmse"]["label"], added["test_nrmse"]["before"]["label"]}
    assert labels == {"test NRMSE, x0 fitted"}
    assert cmp["test_nrmse"]["runs"] == ["swing_1", "swing_3"]


def _load(data):
    from identification.dataset import load_dataset

    return list(load_dataset(data, model_spec=load_spec()).experiments)


def test_text_outputs_share_the_labelled_number(lab, capsys):
    data, model = str(lab / "data"), str(lab / "m.xml")
    expected = f"test NRMSE, x0 fitted {held_out_nrmse(load_spec(model), _load(data)).nrmse:.4f}"
    assert main(["compare", data, "--model", model]) == 0
    compare_out = capsys.readouterr().out
    assert main(["diagnose", data, "--model", model, "--quiet"]) == 0
    diagnose_out = capsys.readouterr().out
    assert expected in compare_out and expected in diagnose_out


def test_a_wrong_effect_at_a_wrong_size_says_the_error_rose(lab, capsys):
    data, model = str(lab / "data"), str(lab / "m.xml")
    argv = ["add-effect", "dry_friction", "--joint", "theta2", "--value", "0.05", "--no-refit",
            "--model", model, "--data", data, "--out", str(lab / "m3.xml"), "--quiet"]  # fmt: skip
    assert main(argv) == ae.EXIT_ROSE
    out = capsys.readouterr().out
    headline = out.splitlines()[0]
    assert "rose" in headline and "the effect does not explain the error" in headline
    assert "lower" not in headline and "fell" not in headline
    doc = _json(capsys, [*argv, "--json", "--report", str(lab / "rep")], code=ae.EXIT_ROSE)
    assert doc["outcome"] == "rose"
    assert doc["test_nrmse"]["after"]["nrmse"] > doc["test_nrmse"]["before"]["nrmse"]
    page = (lab / "rep" / "add_effect.html").read_text()
    assert headline in page.replace("&gt;", ">") and list((lab / "rep").glob("*.png"))  # the page says what the CLI says


def test_outcome_values():
    assert ae.outcome(0.06, 0.07) is ae.Outcome.ROSE
    assert ae.outcome(0.07, 0.06) is ae.Outcome.FELL
    assert ae.outcome(0.06, 0.06) is ae.Outcome.UNCHANGED
    assert ae.outcome(0.06, math.nan) is ae.Outcome.ROSE  # the model with the effect diverged
