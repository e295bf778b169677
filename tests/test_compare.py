"""rotpend compare: scores, closed-loop re-simulation, table, plots and report on data we make."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from identification import compare as cmp
from identification.experiments import Experiment, compile_for, predict
from twin.model import load_spec

H = 0.005
NOISE = 1.5e-3  # rad: one ADC count of the seed's 12-bit sensors over 2 pi


def _experiments():
    t = np.arange(0.0, 4.0, H)
    n = len(t)
    swing = Experiment(
        name="swing",
        kind="free_swing",
        t=t,
        u=np.zeros((n, 1)),
        y=np.column_stack([np.full(n, -math.pi), np.full(n, math.pi / 4)]),
        fixed={"theta1": -math.pi},
    )
    u = 0.3 * np.sin(2 * math.pi * 0.5 * t * (1 + t / 4))
    chirp = Experiment(
        name="chirp",
        kind="chirp",
        t=t,
        u=u[:, None],
        y=np.column_stack([np.full(n, -math.pi), np.zeros(n)]),
        split="test",
    )
    return [swing, chirp]


def _measure(spec, exps, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for e in exps:
        (y,) = predict(compile_for(spec, e), [e])
        y = y + NOISE * rng.standard_normal(y.shape) * np.array([n not in e.fixed for n in e.outputs])
        out.append(Experiment(name=e.name, kind=e.kind, t=e.t, u=e.u, y=y, split=e.split, fixed=e.fixed))
    return out


def test_same_model_scores_at_the_noise_floor_and_a_wrong_one_does_not():
    spec = load_spec()
    data = _measure(spec, _experiments())
    good = cmp.compare(spec, data)
    assert {(s.experiment, s.signal) for s in good.scores} == {
        ("swing", "theta2"),
        ("chirp", "theta1"),
        ("chirp", "theta2"),
    }
    for s in good.scores:
        y = data[[e.name for e in data].index(s.experiment)]
        spread = float(np.std(y.y[:, y.outputs.index(s.signal)]))
        assert s.rms == pytest.approx(NOISE, rel=0.1)  # only the noise is left
        assert s.nrmse == pytest.approx(NOISE / spread, rel=0.15)
        assert s.fit_percent == pytest.approx(100 * (1 - s.nrmse))
    wrong = load_spec()
    wrong.joint("theta2").damping = [4e-4, 0, 0]
    bad = cmp.compare(wrong, data)
    assert bad.score("swing", "theta2").nrmse > 10 * good.score("swing", "theta2").nrmse
    table = cmp.format_table(good, other=bad)
    assert "mean test" in table and "NRMSE before" in table
    assert good.as_dict()["averages"]["test"]["nrmse"] == pytest.approx(good.mean_nrmse("test"))


def test_plots_and_report_are_self_contained(tmp_path):
    from identification.plots import plot_before_after, plot_comparison
    from identification.report import write_report

    spec = load_spec()
    data = _measure(spec, _experiments())
    comp = cmp.compare(spec, data)
    images = plot_comparison(comp, tmp_path)
    images += plot_before_after(comp, comp, tmp_path)
    assert len(images) == 2 * len(data)  # one comparison and one before/after plot per experiment
    assert all(p.stat().st_size > 1000 for p in images)
    page = write_report(
        tmp_path / "r.html", title="t", sections=[cmp.comparison_section(comp, images=images)]
    )
    text = page.read_text()
    assert text.count("data:image/png;base64,") == len(images)
    assert "http://" not in text and "https://" not in text


def test_closed_loop_record_reruns_its_controller():
    pytest.importorskip("twin.loop")
    from twin.controllers import make_controller
    from twin.loop import run_loop
    from twin.model import Twin

    spec = load_spec()
    twin = Twin.from_spec(spec)
    x0 = np.array([0.0, 0.0, 0.05, -0.05, 0.0])
    res = run_loop(twin, make_controller("lqr", spec), x0=x0, duration=3.0)
    exp = Experiment(
        name="cl",
        kind="closed_loop",
        t=res.t,
        u=res.u[:, None],
        y=res.theta.copy(),
        split="test",
        controller={"name": "lqr"},
    )
    (pred,) = cmp.simulate_experiments(spec, [exp])
    assert np.max(np.abs(pred - exp.y)) < 1e-9
    spec2 = load_spec()
    spec2.joint("theta2").frictionloss = 5e-4
    (pred2,) = cmp.simulate_experiments(spec2, [exp])
    assert np.max(np.abs(pred2 - exp.y)) > 1e-3


def test_cli_arguments():
    parser = argparse.ArgumentParser()
    cmp.add_arguments(parser)
    args = parser.parse_args(["data", "--model", "m.xml", "--json"])
    assert args.json and args.model == "m.xml" and args.report is None
