"""Prior residuals in identification.fitting.fit: a MAP fit under Gaussian priors."""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from identification.experiments import Experiment, compile_for, predict
from identification.fitting import FitParameter, Prior, fit
from twin.effects import add_effect
from twin.errors import ParameterError

ACROBOT = Path(__file__).parent / "data" / "acrobot2.xml"
INPUTS = ("tau_shoulder", "tau_elbow")
OUTPUTS = ("q_shoulder", "q_elbow")
NOISE = 0.01  # rad
START = {"q_shoulder": (0.3, 0.0), "q_elbow": (-0.2, 0.0)}


def _run(spec: mujoco.MjSpec, *, fixed: dict | None = None, offset: float = 0.0, seed: int = 0) -> Experiment:
    """A 1 s run from START with sine torques; readings of q_shoulder shifted by ``offset``, plus noise."""
    t = np.arange(200) * 0.005
    u = np.column_stack([0.05 * np.sin(5 * t), 0.02 * np.sin(7 * t)])
    fixed = fixed or {}
    probe = Experiment("r", "other", t, u, np.zeros((len(t), 2)), inputs=INPUTS, outputs=OUTPUTS, fixed=fixed)
    y = predict(compile_for(spec, probe), [probe], initial=[START])[0]
    rng = np.random.default_rng(seed)
    y = y + rng.normal(0.0, NOISE, y.shape)
    y[:, 0] += offset
    for k, name in enumerate(OUTPUTS):
        if name in fixed:
            y[:, k] = fixed[name]
    return Experiment("r", "other", t, u, y, inputs=INPUTS, outputs=OUTPUTS, fixed=fixed)


def _elbow_damping(prior: Prior | None) -> FitParameter:
    def apply(spec: mujoco.MjSpec, value: float) -> None:
        joint = spec.joint("q_elbow")
        joint.damping = [value, *list(joint.damping)[1:]]

    return FitParameter("b_elbow", 0.009, 0.0, 0.1, 0.005, apply, "N m s/rad", prior=prior)


def _offset(prior: Prior | None) -> FitParameter:
    return FitParameter("offset", 0.03, 0.001, 0.2, 0.01,
                        lambda s, v: add_effect(s, "sensor_offset", v, joint="q_shoulder"), "rad", prior=prior)  # fmt: skip


def test_a_parameter_the_data_do_not_see_ends_at_its_prior_mean_with_its_prior_width():
    spec = mujoco.MjSpec.from_file(str(ACROBOT))
    run = _run(spec, fixed={"q_elbow": 0.0})  # the elbow held: its damping is not in the compiled model
    prior = Prior(0.005, 0.002)
    res = fit(spec, [run], [_elbow_damping(prior)], estimate_initial=False, initial=[START],
              weights=dict.fromkeys(OUTPUTS, 1 / NOISE), max_nfev=10)  # fmt: skip
    assert res.values["b_elbow"] == pytest.approx(0.005, abs=1e-6 * prior.sd)
    assert res.prior_z["b_elbow"] == pytest.approx(0.0, abs=1e-6)
    lo, hi = res.intervals["b_elbow"]
    assert (hi - lo) / 2 == pytest.approx(1.959963984540054 * prior.sd, rel=1e-6)  # the posterior is the prior


def test_with_data_the_map_point_is_the_closed_form_of_the_linear_problem():
    """A sensor offset c enters the readings linearly: y_hat = theta + c. With weights w = 1/noise
    the MAP point minimizes sum w^2 (d_i - c)^2 + ((c - mu)/s)^2 over d_i = y_i - theta_i, whose
    minimum is c* = (w^2 sum d_i + mu/s^2) / (n w^2 + 1/s^2)."""
    truth, mu = 0.05, 0.045
    spec = mujoco.MjSpec.from_file(str(ACROBOT))
    run = _run(spec, offset=truth, seed=3)
    n = len(run.t)
    s = NOISE / math.sqrt(n)  # the prior as informative as the data: the MAP point lies halfway
    w = 1 / NOISE
    res = fit(spec, [run], [_offset(Prior(mu, s))], estimate_initial=False, initial=[START],
              weights=dict.fromkeys(OUTPUTS, w), max_nfev=20)  # fmt: skip
    c = res.values["offset"]
    d = run.y[:, 0] - (res.predictions[0][:, 0] - c)  # the data minus the model's own angle
    expected = (w**2 * d.sum() + mu / s**2) / (n * w**2 + 1 / s**2)
    # a linear residual: the forward-difference Jacobian is exact to round-off, LM lands on the minimum
    assert c == pytest.approx(expected, abs=1e-9)
    data_only = float(d.mean())
    assert min(mu, data_only) < c < max(mu, data_only)
    assert res.prior_z["offset"] == pytest.approx((c - mu) / s)
    no_prior = fit(spec, [run], [_offset(None)], estimate_initial=False, initial=[START],
                   weights=dict.fromkeys(OUTPUTS, w), max_nfev=20)  # fmt: skip
    assert no_prior.values["offset"] == pytest.approx(data_only, abs=1e-9)
    assert no_prior.prior_z == {}


@pytest.mark.parametrize("mean, sd", [(0.0, 0.0), (0.0, -1.0), (math.nan, 1.0), (0.0, math.inf)])
def test_a_prior_refuses_a_width_that_is_not_positive_and_finite(mean, sd):
    with pytest.raises(ParameterError, match="prior"):
        Prior(mean, sd)
