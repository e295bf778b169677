"""The rig description (twin.rig) of the shipped model and of another rig, and effects at the rig's scale."""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import pytest

from twin.cli import main
from twin.effects import EFFECTS, add_effect, size_scale
from twin.logging import read_log
from twin.model import ACTUATOR, JOINTS, load_spec
from twin.rig import rig_of

ACROBOT = Path(__file__).parent / "data" / "acrobot2.xml"
G = 9.81

# the shipped rig's plausible effect sizes (lo, hi), as twin.effects has always sized them
SHIPPED_TYPICAL = {
    ("dry_friction", "theta1"): (0.01, 0.5), ("dry_friction", "theta2"): (1e-4, 3e-3),
    ("static_friction", "theta1"): (0.01, 0.5), ("static_friction", "theta2"): (1e-4, 3e-3),
    ("quadratic_drag", "theta1"): (1e-5, 1e-3), ("quadratic_drag", "theta2"): (1e-6, 1e-4),
    ("armature", "theta1"): (1e-4, 5e-3), ("armature", "theta2"): (1e-6, 1e-4),
    ("backlash", "theta1"): (0.005, 0.1),
    ("delay", "motor"): (0.0025, 0.05), ("deadband", "motor"): (0.005, 0.1),
    ("sensor_deadzone", "theta1"): (0.1, 0.5), ("sensor_deadzone", "theta2"): (0.1, 0.5),
    ("sensor_offset", "theta1"): (0.005, 0.1), ("sensor_offset", "theta2"): (0.005, 0.1),
}  # fmt: skip


def test_shipped_rig_is_the_rotpend():
    rig = rig_of(load_spec())
    assert rig.joint_names == JOINTS
    assert rig.actuator_names == (ACTUATOR,)
    motor = rig.actuator(ACTUATOR)
    assert (motor.joint, motor.kind, motor.gain, motor.tau, motor.ctrlrange) == ("theta1", "filter", 39.2954, 0.01, (-1.0, 1.0))
    assert rig.bodies == ("link1", "link2")
    assert [j.convention for j in rig.joints] == ["up", "up"]  # theta = 0 is up (NOTES conventions)
    assert rig.sensed == JOINTS and rig.driven == ("theta1",)
    # gravity torque scales m g c of the subtree each hinge carries (Table 4 masses and lengths)
    m1, c1, m2, c2, l1 = 0.2, 0.01, 0.087972, 0.07, 0.0897
    assert rig.joint("theta1").gravity_torque == pytest.approx((m1 * c1 + m2 * (l1 + c2)) * G, rel=1e-12)
    assert rig.joint("theta2").gravity_torque == pytest.approx(m2 * c2 * G, rel=1e-12)
    # the inertia the hinges see at qpos0: P1 + P2 + 2 P3 and P2
    p1, p2, p3 = m1 * c1**2 + m2 * l1**2 + 0.01076, m2 * c2**2 + 1e-4, m2 * l1 * c2
    assert rig.joint("theta1").inertia == pytest.approx(p1 + p2 + 2 * p3, rel=1e-12)
    assert rig.joint("theta2").inertia == pytest.approx(p2, rel=1e-12)


def test_acrobot_rig_hangs_down_with_two_torque_motors():
    rig = rig_of(mujoco.MjModel.from_xml_path(str(ACROBOT)))
    assert rig.joint_names == ("q_shoulder", "q_elbow")
    assert [(a.name, a.joint, a.kind, a.tau, a.ctrlrange) for a in rig.actuators] == [
        ("tau_shoulder", "q_shoulder", "torque", None, (-2.0, 2.0)),
        ("tau_elbow", "q_elbow", "torque", None, (-1.0, 1.0)),
    ]
    assert [j.convention for j in rig.joints] == ["down", "down"]  # links along -z: zero is hanging
    assert rig.bodies == ("upper", "lower")
    assert rig.joint("q_shoulder").gravity_torque == pytest.approx((0.3 * 0.1 + 0.2 * 0.3) * G, rel=1e-12)
    assert rig.joint("q_elbow").gravity_torque == pytest.approx(0.2 * 0.1 * G, rel=1e-12)
    assert not any(j.sensed for j in rig.joints) and rig.sensed == rig.joint_names  # no sensors: every angle is read


def test_a_tilted_zero_pose_is_other():
    spec = mujoco.MjSpec.from_file(str(ACROBOT))
    spec.body("upper").quat = [math.cos(0.25), 0.0, math.sin(0.25), 0.0]  # 0.5 rad about y
    assert [j.convention for j in rig_of(spec).joints] == ["other", "other"]


def test_backlash_hinge_belongs_to_its_joint():
    spec = load_spec()
    add_effect(spec, "backlash", 0.02, joint="theta1")
    add_effect(spec, "static_friction", 1e-3, joint="theta2")
    rig = rig_of(spec)
    assert rig.joint_names == JOINTS and rig.actuator_names == (ACTUATOR,)
    assert rig.joint("theta1").backlash == "theta1_backlash"
    plain = rig_of(load_spec())
    assert rig.joint("theta1").gravity_torque == pytest.approx(plain.joint("theta1").gravity_torque, rel=1e-12)
    assert rig.joint("theta1").inertia == pytest.approx(plain.joint("theta1").inertia, rel=1e-12)


def test_shipped_typical_ranges_are_exactly_the_rigs_own():
    spec = load_spec()
    places = {(name, where) for name, effect in EFFECTS.items() for where in effect.joints_on(spec)}
    assert places == set(SHIPPED_TYPICAL)
    for (name, where), expected in SHIPPED_TYPICAL.items():
        assert EFFECTS[name].typical_range(where, spec) == expected, (name, where)
        assert EFFECTS[name].typical_range(where) == expected, (name, where)
    defaults = {name: effect.default_joint for name, effect in EFFECTS.items()}
    assert defaults == {"dry_friction": "theta2", "static_friction": "theta2", "quadratic_drag": "theta2",
                        "armature": "theta1", "backlash": "theta1", "delay": "motor", "deadband": "motor",
                        "sensor_deadzone": "theta2", "sensor_offset": "theta1"}  # fmt: skip
    scales = {(n, j): size_scale(n, j, spec) for n, j in SHIPPED_TYPICAL}
    assert {k: v for k, v in scales.items() if v is not None} == {
        (n, j): ("g2" if j == "theta2" else "km")
        for n, j in SHIPPED_TYPICAL if n in ("dry_friction", "static_friction", "quadratic_drag", "armature")
    }  # fmt: skip


def test_effects_go_on_another_rigs_hinges_and_actuators():
    spec = mujoco.MjSpec.from_file(str(ACROBOT))
    assert EFFECTS["dry_friction"].joints_on(spec) == ("q_shoulder", "q_elbow")
    assert EFFECTS["backlash"].joints_on(spec) == ("q_shoulder", "q_elbow")  # both are driven
    assert EFFECTS["delay"].joints_on(spec) == ("tau_shoulder", "tau_elbow")
    assert EFFECTS["dry_friction"].default_on(spec) == "q_elbow"
    assert size_scale("dry_friction", "q_elbow", spec) == "g2"  # torque sources: compared to gravity


def _scaled_masses(k: float) -> mujoco.MjSpec:
    spec = mujoco.MjSpec.from_file(str(ACROBOT))
    for body in ("upper", "lower"):
        spec.body(body).mass = k * spec.body(body).mass
    return spec


def test_derived_friction_range_scales_with_the_masses():
    one, two = _scaled_masses(1.0), _scaled_masses(2.0)
    for joint in ("q_shoulder", "q_elbow"):
        lo1, hi1 = EFFECTS["dry_friction"].typical_range(joint, one)
        lo2, hi2 = EFFECTS["dry_friction"].typical_range(joint, two)
        assert (lo2, hi2) == pytest.approx((2 * lo1, 2 * hi1), rel=1e-12)
    # the elbow's range is its gravity torque m2 c2 g times 1e-3 .. 0.2 (twin.effects._FRICTION_RANGE)
    assert EFFECTS["dry_friction"].typical_range("q_elbow", one) == pytest.approx((1e-3 * 0.1962, 0.2 * 0.1962))
    lo, hi = EFFECTS["armature"].typical_range("q_elbow", one)
    assert (lo, hi) == pytest.approx((2e-3 * 0.003, 0.5 * 0.003))  # m2 c2^2 + I2 = 0.003 kg m^2


def test_a_stated_range_overrides_the_derived_one():
    spec = mujoco.MjSpec.from_file(str(ACROBOT))
    spec.add_numeric(name="effect_typical_dry_friction_q_elbow", data=[0.01, 0.4], size=2)
    assert EFFECTS["dry_friction"].typical_range("q_elbow", spec) == (0.01, 0.4)


def test_cli_runs_on_another_rig(tmp_path, capsys):
    csv = tmp_path / "run.csv"
    assert main(["simulate", "--model", str(ACROBOT), "--out", str(csv), "--duration", "0.5"]) == 0
    assert csv.read_text().splitlines()[0] == "t,u,q_shoulder,q_elbow"
    assert "no keyframe 'down_down': starting from qpos0" in capsys.readouterr().err
    log = tmp_path / "x.mcap"
    assert main(["control", "none", "--model", str(ACROBOT), "--log", str(log), "--duration", "0.5"]) == 0
    assert read_log(log).state_fields == ("dq_shoulder", "dq_elbow", "q_shoulder", "q_elbow", "T")
    assert main(["replay", str(log), "--json"]) == 0
    assert '"q_elbow"' in capsys.readouterr().out
    assert main(["control", "lqr", "--model", str(ACROBOT)]) == 2
    assert "designed on the rotpend form" in capsys.readouterr().err
    assert main(["crosscheck", "--model", str(ACROBOT)]) == 0
    assert capsys.readouterr().out.count("not the rotpend form") == 1


def test_simulate_names_the_keyframes_a_model_has(capsys):
    assert main(["simulate", "--model", str(ACROBOT), "--keyframe", "up", "--out", "/nonexistent.csv"]) == 2
    assert "no keyframe 'up'; its keyframes: none" in capsys.readouterr().err


def test_backlash_on_a_slender_link_keeps_the_axis_inertia_and_a_physical_tensor():
    """A slender link (small moment about its own length) whose hinge-axis moment gives its rotor
    share to the armature must still compile, and the axis moment plus armature is unchanged."""
    path = Path(__file__).parent / "data" / "torque_pendulum.xml"
    spec = mujoco.MjSpec.from_file(str(path))
    before = spec.compile()
    axis_before = before.body_inertia[before.body("upper").id][1] + before.dof_armature[before.joint("shoulder").dofadr[0]]
    add_effect(spec, "backlash", 0.02, joint="shoulder")
    model = spec.compile()
    inertia = model.body_inertia[model.body("upper").id]
    axis_after = inertia[1] + model.dof_armature[model.joint("shoulder").dofadr[0]]
    assert axis_after == pytest.approx(axis_before, rel=1e-12)
    a, b, c = sorted(inertia)
    assert a + b >= c
