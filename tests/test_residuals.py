"""Residual tests and "where it fails" features on signals with known defects.

Data come from identification.experiments.predict on the shipped model with an effect set by hand,
so each feature is checked against physics we put there.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from identification import residuals as res
from identification.experiments import Experiment, compile_for, predict
from twin.model import load_spec

H = 0.005


def _swing(a0: float, *, seconds: float = 10.0) -> Experiment:
    t = np.arange(0.0, seconds, H)
    y = np.column_stack([np.full(len(t), -math.pi), np.full(len(t), a0)])
    return Experiment(
        name=f"swing{a0:.2f}",
        kind="free_swing",
        t=t,
        u=np.zeros((len(t), 1)),
        y=y,
        fixed={"theta1": -math.pi},
    )


def _simulate(exps, *, frictionloss=0.0, damping=(4e-5, 0.0, 0.0), deadzone=None):
    spec = load_spec()
    spec.joint("theta2").frictionloss = frictionloss
    spec.joint("theta2").damping = list(damping)
    if deadzone is not None:
        spec.add_numeric(name="effect_deadzone_theta2", data=list(deadzone))
    model = compile_for(spec, exps[0])
    return predict(model, exps, nthread=2)


def test_white_noise_passes_and_coloured_noise_fails():
    rng = np.random.default_rng(1)
    n = 4000
    white = rng.standard_normal(n)
    u = rng.standard_normal(n)
    test = res.correlation_test(white, u)
    assert test.band == pytest.approx(2.58 / math.sqrt(n))
    # per-lag 1% false alarms: at most a couple of 50 lags outside the band
    assert test.auto_outside <= 0.06 and test.cross_outside <= 0.06
    coloured = np.zeros(n)
    for k in range(1, n):
        coloured[k] = 0.9 * coloured[k - 1] + white[k]
    assert not res.correlation_test(coloured, u).white


def test_cross_correlation_peak_finds_the_unmodelled_lag():
    rng = np.random.default_rng(2)
    n = 3000
    u = rng.standard_normal(n)
    e = 0.5 * np.concatenate([np.zeros(7), u[:-7]]) + 0.1 * rng.standard_normal(n)
    test = res.correlation_test(e, u)
    assert test.cross_peak_lag == 7
    assert not test.independent
    delay = res.input_delay(u, e, h=H)
    assert delay.lag == 7 and delay.seconds == pytest.approx(0.035) and delay.significant


def test_model_error_model_falsifies_only_where_there_is_error():
    rng = np.random.default_rng(3)
    n = 4000
    u = rng.standard_normal(n)
    noise = 0.05 * rng.standard_normal(n)
    mem = res.model_error_model(u, noise, h=H, order=10)
    assert mem.falsified_fraction < 0.1
    low_pass = np.convolve(u, np.full(5, 0.1))[:n] + noise
    mem = res.model_error_model(u, low_pass, h=H, order=10)
    assert mem.falsified[0] and mem.explained > 0.8
    assert mem.g[:5] == pytest.approx(np.full(5, 0.1), abs=0.01)


@pytest.mark.parametrize(
    ("effect", "law"),
    [
        ({"damping": (4e-4, 0.0, 0.0)}, "exponential"),
        ({"frictionloss": 3e-4}, "linear"),
        ({"damping": (4e-5, 3e-4, 0.0)}, "quadratic"),
    ],
)
def test_decay_envelope_tells_dry_viscous_and_quadratic_apart(effect, law):
    exp = _swing(math.pi / 4)
    (y,) = _simulate([exp], **effect)
    env = res.decay_envelope(exp.t, y[:, 1], centre=0.0)
    assert env.law == law
    assert len(env.amplitude) >= 10
    assert np.all(np.diff(env.amplitude) < 0)


def test_flat_band_found_where_the_sensor_sticks_and_not_elsewhere():
    exps = [_swing(3 * math.pi / 4), _swing(-5 * math.pi / 6)]
    zone = (1.476549, 1.822123)
    stuck = _simulate(exps, deadzone=zone)
    measured = [
        Experiment(name=e.name, kind=e.kind, t=e.t, u=e.u, y=y, fixed=e.fixed)
        for e, y in zip(exps, stuck, strict=True)
    ]
    bands = res.flat_bands(measured, "theta2")
    assert len(bands) == 1
    assert bands[0].lo == pytest.approx(zone[0], abs=0.03)
    assert bands[0].hi == pytest.approx(zone[1], abs=0.06)
    clean = _simulate(exps)
    measured = [
        Experiment(name=e.name, kind=e.kind, t=e.t, u=e.u, y=y, fixed=e.fixed)
        for e, y in zip(exps, clean, strict=True)
    ]
    assert res.flat_bands(measured, "theta2") == ()


def test_error_breakdown_reversals_and_bins_locate_a_dry_friction_error():
    exps = [_swing(math.pi / 4), _swing(-3 * math.pi / 4)]
    truth = _simulate(exps, frictionloss=3e-4)
    measured = [
        Experiment(name=e.name, kind=e.kind, t=e.t, u=e.u, y=y, fixed=e.fixed, split=s)
        for e, y, s in zip(exps, truth, ("train", "test"), strict=True)
    ]
    model = _simulate(measured)
    table = res.error_breakdown(measured, model, window=1.0)
    assert [c.signal for c in table.cells] == ["theta2", "theta2"]
    assert table.cells[0].rms >= table.cells[1].rms > 0
    worst = table.cells[0]
    assert worst.worst_rms >= worst.rms
    e = measured[0].y[:, 1] - model[0][:, 1]
    binned = res.binned_residual("theta2", measured[0].y[:, 1], e, bins=8)
    assert binned.count.sum() == len(e)
    assert binned.overall_rms == pytest.approx(math.sqrt(np.mean(e**2)), rel=1e-9)
    rev = res.reversal_residual(measured[0].y[:, 1], e, h=H)
    assert rev.events > 20
    near = res.band_residual(measured[0].y[:, 1], e, bands=[(6.0, 2 * math.pi)], what="near wrap")
    assert 0 < near.fraction_inside < 1


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="NaN"):
        res.correlation_test(np.array([0.0, np.nan, 1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match="samples"):
        res.correlation_test(np.zeros(100), np.zeros(99), max_lag=5)
    with pytest.raises(ValueError, match="window"):
        res.error_breakdown([], [], window=0.0)
