"""Identification of a hinge chain not in the rotpend form (tests/data/acrobot2.xml: two torque motors)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from identification.experiments import Experiment, compile_for, predict
from identification.fitting import fit
from identification.rig_identify import RigIdentifyResult
from identification.rig_parameters import (
    DEFAULT_PRIORS,
    actuator_kind,
    in_rotpend_form,
    rig_fit_parameters,
)
from identification.staged import identify
from twin.cli import main
from twin.model import load_spec

ACROBOT = Path(__file__).parent / "data" / "acrobot2.xml"
INPUTS = ("tau_shoulder", "tau_elbow")
OUTPUTS = ("q_shoulder", "q_elbow")
NOISE = 1e-3  # rad, white noise on each reading
DAMPING = {"q_shoulder": 0.02, "q_elbow": 0.01}  # the plant's: twice the MJCF's


def _plant() -> mujoco.MjSpec:
    """acrobot2 with its masses x1.1 and its damping x2."""
    spec = mujoco.MjSpec.from_file(str(ACROBOT))
    for body in ("upper", "lower"):
        spec.body(body).mass *= 1.1
    for joint, b in DAMPING.items():
        spec.joint(joint).damping = [b, 0.0, 0.0]
    return spec


def _runs(spec: mujoco.MjSpec, seed: int = 0) -> list[Experiment]:
    """Six 2 s runs of torque sines and chirps from rest at random angles (swings of a few tenths
    of a radian: not chaotic), 4 train, 2 test, kinds other, sine and chirp."""
    rng = np.random.default_rng(seed)
    t = np.arange(400) * 0.005
    out = []
    for k, kind in enumerate(("other", "sine", "chirp", "other", "sine", "other")):
        f1, f2 = rng.uniform(0.5, 3.0, 2)
        a1, a2 = rng.uniform(0.1, 0.3), rng.uniform(0.03, 0.1)
        if kind == "chirp":
            u = np.column_stack([a1 * np.sin(2 * np.pi * (0.3 + t) * t), a2 * np.sin(2 * np.pi * (0.5 + 1.5 * t) * t)])
        else:
            u = np.column_stack([a1 * np.sin(2 * np.pi * f1 * t), a2 * np.sin(2 * np.pi * f2 * t + 1.0)])
        init = {j: (float(rng.uniform(-0.3, 0.3)), 0.0) for j in OUTPUTS}
        probe = Experiment(f"run_{k}", kind, t, u, np.zeros((len(t), 2)), inputs=INPUTS, outputs=OUTPUTS)
        y = predict(compile_for(spec, probe), [probe], initial=[init])[0] + rng.normal(0.0, NOISE, (len(t), 2))
        out.append(Experiment(f"run_{k}", kind, t, u, y, split="test" if k >= 4 else "train", inputs=INPUTS,
                              outputs=OUTPUTS))  # fmt: skip
    return out


def _mse_in_noise_variances(spec: mujoco.MjSpec, runs: list[Experiment]) -> float:
    """Mean square of y - y_hat over the runs, each from its estimated initial state, over NOISE^2."""
    ev = fit(spec, runs, [], estimate_initial=True, estimate_initial_angles=True, max_nfev=10)
    r = np.concatenate([(e.y - p).ravel() for e, p in zip(runs, ev.predictions, strict=True)])
    return float(np.mean(r**2)) / NOISE**2


def test_the_chain_parameters_of_another_rig_are_read_by_name_with_priors_from_its_values():
    spec = mujoco.MjSpec.from_file(str(ACROBOT))
    assert not in_rotpend_form(spec)
    assert in_rotpend_form(load_spec(None))
    assert [actuator_kind(a) for a in spec.actuators] == ["torque", "torque"]  # measured torques: nothing to fit
    params = {p.name: p for p in rig_fit_parameters(spec)}
    assert sorted(params) == sorted(
        ["mass@upper", "length@upper", "com@upper", "inertia@upper", "mass@lower", "com@lower", "inertia@lower",
         "damping@q_shoulder", "damping@q_elbow"])  # fmt: skip
    assert params["com@upper"].value == pytest.approx(0.1)  # along the link, towards the elbow (-z)
    assert params["mass@upper"].prior.sd == pytest.approx(DEFAULT_PRIORS.mass * 0.3)
    assert params["com@lower"].prior.sd == pytest.approx(DEFAULT_PRIORS.com * 0.1)  # the end link: to its COM
    out = spec.copy()
    for name, value in (("mass@lower", 0.25), ("com@lower", 0.12), ("inertia@lower", 0.002), ("damping@q_elbow", 0.3)):
        params[name].apply(out, value)
    assert out.body("lower").mass == 0.25
    np.testing.assert_allclose(out.body("lower").ipos, [0.0, 0.0, -0.12])
    np.testing.assert_allclose(out.body("lower").inertia, [0.002] * 3)
    assert list(out.joint("q_elbow").damping) == [0.3, 0.0, 0.0]
    shipped = {p.name for p in rig_fit_parameters(load_spec(None))}
    assert {"gain@motor", "tau@motor"} <= shipped  # a filtered motor has gain and lag


def test_generic_identify_recovers_the_damping_and_reaches_the_noise_floor():
    """The plant is acrobot2 with masses x1.1 and damping x2; the fit starts from acrobot2. The
    damping enters the dynamics on its own (the torque is measured, so no common scale is free):
    its 95 % interval must cover the truth. Test runs: with each run's 4 initial-state values
    estimated, E[MSE] = (1 - 4/800) NOISE^2 per run and its relative sd sqrt(2 / 1600) = 3.5 % over
    the two test runs, the model's parameter error adds ~ p/n << 1 %: 1.15 is over 4 sd above 1.
    The start model must be far above it (masses 10 % and damping 2x off)."""
    start = mujoco.MjSpec.from_file(str(ACROBOT))
    runs = _runs(_plant())
    test = [e for e in runs if e.split == "test"]
    res = identify(start, runs, quiet=True)
    assert isinstance(res, RigIdentifyResult)
    assert res.stages[0].experiments == ("run_0", "run_1", "run_2", "run_3")  # kind other included
    for joint, b in DAMPING.items():
        lo, hi = res.fit.intervals[f"damping@{joint}"]
        assert lo <= b <= hi, (joint, lo, b, hi)
    assert _mse_in_noise_variances(start, test) > 10.0
    assert _mse_in_noise_variances(res.spec, test) < 1.15
    assert {t.title for t in res.tables} == {"runs of kind other", "runs of kind sine", "runs of kind chirp"}


def _write_dataset(folder: Path, runs: list[Experiment]) -> None:
    lines = ["[dataset.columns]", 'time = "t"', 'inputs = { T1 = "tau_shoulder", T2 = "tau_elbow" }',
             'outputs = { a1 = "q_shoulder", a2 = "q_elbow" }']  # fmt: skip
    for e in runs:
        rows = [f"{t:.17g},{u[0]:.17g},{u[1]:.17g},{y[0]:.17g},{y[1]:.17g}" for t, u, y in zip(e.t, e.u, e.y, strict=True)]
        (folder / f"{e.name}.csv").write_text("t,T1,T2,a1,a2\n" + "\n".join(rows) + "\n")
        lines += ["", "[[experiment]]", f'name = "{e.name}"', f'file = "{e.name}.csv"', f'kind = "{e.kind}"',
                  f'split = "{e.split}"']  # fmt: skip
    (folder / "dataset.toml").write_text("\n".join(lines) + "\n")


def test_identify_cli_on_another_rig_prints_the_posterior_and_writes_the_fitted_model(tmp_path, capsys):
    runs = _runs(_plant(), seed=1)
    _write_dataset(tmp_path, runs)
    out = tmp_path / "fitted.xml"
    assert main(["identify", str(tmp_path), "--model", str(ACROBOT), "--out", str(out), "--json", "--quiet"]) == 0
    doc = json.loads(capsys.readouterr().out)
    rows = {r["name"]: r for r in doc["parameters"]}
    assert len(rows) == 9  # the upper link's length, mass, com, inertia; the lower's three; two dampings
    assert all(r["at_bound"] is None for r in rows.values())
    assert all(r["prior_mean"] is not None and r["z"] is not None for r in rows.values())
    # the (m, c, I) of a link: the data fix combinations, the prior the split
    assert any({a.split("@")[1], b.split("@")[1]} == {"lower"} for a, b, _ in doc["not_separable"])
    fitted = mujoco.MjSpec.from_file(str(out))
    for joint in DAMPING:
        assert fitted.joint(joint).damping[0] == rows[f"damping@{joint}"]["value"]
    assert main(["identify", str(tmp_path), "--model", str(ACROBOT), "--out", str(out), "--start", "table4"]) == 2
    assert "--start table4" in capsys.readouterr().err


def test_a_candidate_refit_on_another_rig_fits_the_effect_with_the_chain_parameters():
    """Dry friction hidden on the elbow (0.02 N m, about a tenth of the lower link's gravity torque):
    the MAP refit with it moves the chain's physical parameters under their priors, not the
    rotpend's combinations, recovers the size within 3 standard errors and brings the test windows'
    mean squared residual (in noise variances, each window from its fitted initial state) to the
    floor: 4 initial-state values fitted per window of >= 100 samples of two signals leave E[MSE]
    >= 0.98, its sampling sd over the 1600 test residuals is sqrt(2 / 1600) = 3.5 %, and the floor
    estimated from the data adds a few %: 1.15 is beyond all three. Without the effect no parameter
    set gets there: the friction decelerates the elbow by 0.02 / 0.003 = 6.7 rad/s^2 (its inertia
    about the hinge), switching sign at each velocity reversal, which no initial state of a window
    absorbs: errors of centiradians against a noise of 1e-3 rad, far above 10 noise variances."""
    from identification.diagnosis.candidate import Candidate
    from identification.diagnosis.refit import refit
    from identification.diagnosis.search import diagnosis_data
    from twin.effects import add_effect

    plant = _plant()
    add_effect(plant, "dry_friction", 0.02, joint="q_elbow")
    spec = mujoco.MjSpec.from_file(str(ACROBOT))
    data = diagnosis_data(spec, _runs(plant))
    added = Candidate.on(spec, "dry_friction", "q_elbow")
    lo, hi = added.typical
    start = math.sqrt(lo * hi)  # the search's start when the score test finds no size
    with_effect = refit(spec, data, reference=spec, added=added, size=start, nthread=2)
    assert abs(with_effect.value - 0.02) < 3 * with_effect.stderr
    assert set(with_effect.parameters) == {p.name for p in rig_fit_parameters(spec)}
    assert with_effect.effects == (("dry_friction", "q_elbow", with_effect.value),)
    assert with_effect.test.mse < 1.15
    without = refit(spec, data, reference=spec, nthread=2)
    assert without.added is None and without.effects == ()
    assert without.test.mse > 10.0


SPATIAL = """<mujoco model="spatial3">
  <compiler angle="radian" inertiafromgeom="false"/>
  <worldbody>
    <body name="base">
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0.05 0 0" mass="1.0" fullinertia="0.02 0.025 0.03 0.001 0.0 0.002"/>
      <body name="arm" pos="0.1 0 0">
        <joint name="pitch" type="hinge" axis="0 1 0" damping="0.2"/>
        <inertial pos="0.1 0.01 0" mass="0.5" quat="0.9238795 0 0 0.3826834" diaginertia="0.004 0.003 0.001"/>
        <body name="tip" pos="0.3 0 0">
          <joint name="roll" type="hinge" axis="1 0 0"/>
          <inertial pos="0 0 0.05" mass="0.1" diaginertia="0.0002 0.0002 0.0001"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <general name="drive" joint="yaw" dyntype="filterexact" dynprm="0.02" gainprm="3"/>
  </actuator>
</mujoco>"""


def test_a_spatial_chain_gets_axis_inertias_of_its_full_and_rotated_tensors():
    spec = mujoco.MjSpec.from_string(SPATIAL)
    params = {p.name: p for p in rig_fit_parameters(spec)}
    model = spec.compile()
    for body, axis in (("base", [0, 0, 1]), ("arm", [0, 1, 0]), ("tip", [1, 0, 0])):
        b = model.body(body)
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, b.iquat)
        R = R.reshape(3, 3)
        expected = float(np.asarray(axis) @ R @ np.diag(b.inertia) @ R.T @ np.asarray(axis))  # the compiler's own
        assert params[f"inertia@{body}"].value == pytest.approx(expected, rel=1e-6)
    assert params["com@arm"].value == pytest.approx(0.1)  # along the link towards the tip (+x)
    assert params["com@tip"].value == pytest.approx(0.05)  # the end link: towards its centre of mass
    assert params["gain@drive"].value == 3.0 and params["tau@drive"].value == 0.02
    out = spec.copy()
    params["inertia@base"].apply(out, 2 * params["inertia@base"].value)
    np.testing.assert_allclose(out.body("base").fullinertia, 2 * np.asarray(spec.body("base").fullinertia))
    params["com@arm"].apply(out, 0.15)
    np.testing.assert_allclose(out.body("arm").ipos, [0.15, 0.01, 0.0])  # the sideways offset kept
    assert out.compile().body("base").mass[0] == 1.0
