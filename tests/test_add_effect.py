"""rotpend add-effect: the written MJCF carries the effect, loads in plain mujoco, and the error falls."""

from __future__ import annotations

import argparse
import json
import math
import re

import mujoco
import numpy as np
import pytest

from identification import add_effect as ae
from identification.experiments import Experiment, compile_for, predict
from twin.effects import add_effect, effect_value
from twin.errors import ModelError
from twin.model import load_spec

H = 0.005
NOISE = 1.5e-3


def _swings(spec, *, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 4.0, H)
    n = len(t)
    out = []
    for k, a0 in enumerate((math.pi / 4, -3 * math.pi / 4, 2.0, -1.0)):
        e = Experiment(
            name=f"swing_{k}",
            kind="free_swing",
            t=t,
            u=np.zeros((n, 1)),
            y=np.column_stack([np.full(n, -math.pi), np.full(n, a0)]),
            fixed={"theta1": -math.pi},
            split="test" if k % 2 else "train",
        )
        (y,) = predict(compile_for(spec, e), [e])
        y[:, 1] += NOISE * rng.standard_normal(n)
        out.append(Experiment(name=e.name, kind=e.kind, t=t, u=e.u, y=y, fixed=e.fixed, split=e.split))
    return out


def test_dry_friction_is_recovered_and_the_error_falls():
    truth = load_spec()
    add_effect(truth, "dry_friction", 4e-4, joint="theta2")
    data = _swings(truth)
    added = ae.add_and_refit(load_spec(), data, "dry_friction", joint="theta2", max_nfev=6)
    assert added.value == pytest.approx(4e-4, rel=0.15)
    before, after = added.before.mean_nrmse("test"), added.after.mean_nrmse("test")
    assert before > 5 * after
    d = added.as_dict()
    assert d["unit"] == "N m" and len(d["table"]) == 4
    assert effect_value(added.spec, "dry_friction", joint="theta2") == pytest.approx(added.value)
    # the search on this one candidate decides as diagnose would: the effect passes the LR test
    assert added.decision is not None and added.decision.missing, added.decision
    assert (added.decision.effect, added.decision.joint) == ("dry_friction", "theta2")
    assert added.decision.size == added.value and added.decision.statistic > added.decision.threshold


def test_written_model_loads_in_plain_mujoco_and_keeps_sensor_effects(tmp_path):
    from twin.parameters import save_model

    data = _swings(load_spec())
    added = ae.add_and_refit(load_spec(), data, "sensor_offset", joint="theta2", value=0.02, refit=False)
    assert added.after.mean_nrmse("test") > added.before.mean_nrmse("test")  # data had no offset
    path = save_model(added.spec, tmp_path / "m2.xml")
    model = mujoco.MjModel.from_xml_path(str(path))
    nid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, "effect_offset_theta2")
    assert nid >= 0 and model.numeric_data[model.numeric_adr[nid]] == pytest.approx(added.value)


def test_no_refit_writes_the_value_and_refuses_duplicates():
    truth = load_spec()
    data = _swings(truth)
    added = ae.add_and_refit(load_spec(), data, "quadratic_drag", value=1e-5, refit=False)
    assert effect_value(added.spec, "quadratic_drag", joint="theta2") == 1e-5
    with pytest.raises(ModelError, match="already"):
        ae.add_and_refit(added.spec, data, "quadratic_drag", value=1e-5, refit=False)
    with pytest.raises(ModelError, match="unknown effect"):
        ae.add_and_refit(load_spec(), data, "warp_drive")


def test_cli_writes_model_and_json(tmp_path, capsys):
    from identification.dataset import write_dataset

    truth = load_spec()
    add_effect(truth, "dry_friction", 4e-4, joint="theta2")
    data = _swings(truth)
    folder = tmp_path / "data"
    write_dataset(folder, data)
    model = tmp_path / "m.xml"
    from twin.parameters import save_model

    save_model(load_spec(), model)
    parser = argparse.ArgumentParser()
    ae.add_arguments(parser)
    out = tmp_path / "m2.xml"
    args = parser.parse_args(
        ["dry_friction", "--model", str(model), "--data", str(folder), "--out", str(out), "--json"]
    )
    assert ae.run(args) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["effect"] == "dry_friction" and doc["value"] == pytest.approx(4e-4, rel=0.15)
    assert doc["mean_nrmse"]["test"]["after"] < doc["mean_nrmse"]["test"]["before"] / 5
    spec2 = load_spec(out)
    assert effect_value(spec2, "dry_friction", joint="theta2") == pytest.approx(doc["value"])


def test_cli_prints_the_likelihood_ratio_test_of_the_refitted_effect(tmp_path, capsys):
    from identification.dataset import write_dataset
    from twin.cli import main
    from twin.parameters import save_model

    truth = load_spec()
    add_effect(truth, "dry_friction", 4e-4, joint="theta2")
    write_dataset(tmp_path / "data", _swings(truth))
    save_model(load_spec(), tmp_path / "m.xml")
    code = main(["add-effect", "dry_friction", "--joint", "theta2", "--model", str(tmp_path / "m.xml"),
                 "--data", str(tmp_path / "data"), "--out", str(tmp_path / "m2.xml"), "--quiet"])  # fmt: skip
    assert code == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("likelihood-ratio test")]
    assert len(lines) == 1, lines
    found = re.fullmatch(r"likelihood-ratio test against the model without it: LR (\d+\.\d), critical (\d+\.\d): "
                         r"the data need it", lines[0])  # fmt: skip
    assert found, lines[0]
    assert float(found[1]) > float(found[2]) == pytest.approx(9.0, abs=0.05)  # chi2(1) at 1 - ALPHA


def test_cli_bad_input_is_one_line_error(tmp_path, capsys):
    from twin.cli import main

    code = main(
        [
            "add-effect",
            "warp_drive",
            "--model",
            "x.xml",
            "--data",
            str(tmp_path),
            "--out",
            str(tmp_path / "o.xml"),
        ]
    )
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "warp_drive" in err[0]


def test_cli_no_refit_says_what_it_does(tmp_path, capsys):
    from identification.dataset import write_dataset
    from twin.cli import main
    from twin.parameters import save_model

    write_dataset(tmp_path / "data", _swings(load_spec())[:2])
    save_model(load_spec(), tmp_path / "m.xml")
    out = tmp_path / "m2.xml"
    code = main(["add-effect", "quadratic_drag", "--value", "1e-05", "--no-refit", "--model", str(tmp_path / "m.xml"),
                 "--data", str(tmp_path / "data"), "--out", str(out)])  # fmt: skip
    assert code == ae.EXIT_ROSE  # the data has no drag: the error rises
    captured = capsys.readouterr()
    err = captured.err
    assert "refit" in err and "refitting" not in err
    assert "quadratic_drag of size 1e-05 as given (no refit)" in err
    assert "likelihood-ratio" not in captured.out  # nothing refitted, nothing tested
    assert effect_value(load_spec(out), "quadratic_drag", joint="theta2") == 1e-5
