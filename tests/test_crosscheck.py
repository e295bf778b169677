"""rotpend crosscheck: passes on the shipped model, fails on a wrong parameter, flags missing physics."""

from __future__ import annotations

import dataclasses
import json

import pytest

from twin import crosscheck as cc
from twin.model import DEFAULT_MODEL, load_spec
from twin.parameters import read_identifiable, save_model


@pytest.fixture(scope="module")
def report():
    return cc.crosscheck(DEFAULT_MODEL)


def test_shipped_model_passes(report):
    # three instantaneous errors, the step differencing, three per equilibrium (modal, R(hA) map,
    # stability and ranks), one per trajectory run, the chirp's convergence order
    runs = cc.trajectory_runs()
    assert len(report.checks) == 3 + 1 + 3 * len(cc.EQUILIBRIA) + len(runs) + 1
    failed = [c.name for c in report.checks if c.passed is not True]
    assert failed == []
    assert report.unmodelled == ()
    assert report.passed


def test_instantaneous_error_near_machine_precision(report):
    inst = [c for c in report.checks if c.name.startswith("instantaneous")]
    assert len(inst) == 3
    assert all(c.value < 1e-11 for c in inst)


def test_mujoco_linearization_is_rk4_of_the_analytic_one(report):
    assert [r.name for r in report.equilibria] == list(cc.EQUILIBRIA)
    for row in report.equilibria:
        assert row.rk4_map_error < cc.FD_TOL
        assert row.modal_passed
        fast_mj = min(row.eig_mujoco, key=lambda v: v.real).real
        fast = min(row.eig_analytic, key=lambda v: v.real)
        h = report.timestep
        predicted = (cc.np.log(cc.rk4_factor(fast * h)) / h).real
        assert fast_mj == pytest.approx(predicted, rel=1e-6)
        assert (row.stable_mujoco, row.ctrb_rank_mujoco, row.obsv_rank_mujoco) == (
            row.stable_analytic, row.ctrb_rank, row.obsv_rank)
    assert [r.name for r in report.equilibria if r.stable_analytic] == ["down_down"]


def test_trajectories_and_convergence(report):
    assert len(report.trajectories) == len(cc.trajectory_runs())
    assert all(t["duration_s"] >= 2.0 for t in report.trajectories)
    errors = [c["max_angle_error_rad"] for c in report.convergence]
    assert [c["timestep_s"] for c in report.convergence] == list(cc.CONVERGENCE_STEPS)
    assert errors == sorted(errors, reverse=True)
    assert all(c["observed_order"] >= cc.ORDER_MIN for c in report.convergence[1:])


def test_report_prints_the_table_and_json(report):
    text = cc.format_report(report)
    assert "down_down" in text and "MuJoCo" in text and "crosscheck: passed" in text
    data = json.loads(json.dumps(cc.report_dict(report)))
    assert data["passed"] is True
    assert len(data["equilibria"]) == 4
    assert data["checks"][0]["tolerance"] == cc.INSTANT_TOL


@pytest.mark.parametrize(("name", "factor"), [("b1", 1.01), ("P3", 0.99), ("tau_e", 1.001)])
def test_a_wrong_parameter_fails(name, factor):
    p = read_identifiable(load_spec())
    wrong = dataclasses.replace(p, **{name: getattr(p, name) * factor})
    result = cc.crosscheck(DEFAULT_MODEL, params=wrong, n_random=200, trajectories=False)
    assert not result.passed
    inst = [c for c in result.checks if c.name.startswith("instantaneous")]
    assert any(c.passed is False for c in inst)
    assert any(c.passed is False for c in result.checks if "R(hA)" in c.name)


@pytest.mark.parametrize(
    ("edit", "effect"),
    [
        (lambda s: setattr(s.joint("theta2"), "frictionloss", 3e-4), "frictionloss"),
        (lambda s: setattr(s.joint("theta1"), "damping", [5.33518, 0.1, 0.0]), "polynomial damping"),
        (lambda s: setattr(s.joint("theta1"), "armature", 1e-4), "armature"),
    ],
)
def test_unmodelled_effects_are_flagged_and_skipped(tmp_path, edit, effect):
    spec = load_spec()
    edit(spec)
    path = save_model(spec, tmp_path / "variant.xml")
    result = cc.crosscheck(path)
    assert any(effect in e for e in result.unmodelled)
    assert len(result.checks) == 3  # one skipped check per part: instantaneous, linearization, trajectories
    assert all(c.passed is None for c in result.checks)
    assert all(effect in c.note for c in result.checks)
    assert "NOTE" in cc.format_report(result)
    assert len(result.equilibria) == 4 and result.equilibria[0].eig_mujoco == ()


def test_backlash_joint_is_flagged(tmp_path):
    spec = load_spec()
    link1 = spec.body("link1")
    hub = link1.add_body(name="hub")
    hub.add_joint(name="theta1_backlash", type=cc.mujoco.mjtJoint.mjJNT_HINGE, axis=[0, -1, 0],
                  range=[-0.01, 0.01], limited=cc.mujoco.mjtLimited.mjLIMITED_TRUE)
    hub.mass = 1e-3
    hub.inertia = [1e-6, 1e-6, 1e-6]
    hub.explicitinertial = True
    effects = cc.unmodelled_effects(spec.compile())
    assert any("theta1_backlash" in e for e in effects)
    assert "joint limits" in effects


def test_step_differencing_agrees_with_mjd_transition_fd():
    from twin.model import Twin

    assert cc.validate_step_jacobians(Twin.from_file()) < 1e-9


def test_actuator_delay_is_flagged():
    spec = load_spec()
    motor = spec.actuator("motor")
    motor.nsample = 4
    motor.delay = 0.01
    assert cc.unmodelled_effects(spec.compile()) == ("actuator delay",)


@pytest.mark.slow
def test_a_first_order_integrator_fails_the_trajectory_checks(tmp_path):
    """implicitfast at 1 ms (NOTES: the fast pole lands near -398 rad/s) is not accurate enough."""
    spec = load_spec()
    spec.option.integrator = cc.mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.timestep = 0.001
    result = cc.crosscheck(save_model(spec, tmp_path / "implicit.xml"))
    assert not result.passed
    trajectories = [c for c in result.checks if c.name.startswith("trajectory")]
    assert len(trajectories) == len(cc.trajectory_runs())
    assert all(c.passed is False for c in trajectories)
    fast = min(result.equilibria[0].eig_mujoco, key=lambda v: v.real).real
    assert fast == pytest.approx(-398, abs=1)
