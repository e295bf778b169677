"""twin.effects: every effect compiles, survives to_xml, reads back exactly and shows in simulation."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from identification.experiments import Experiment, compile_for, predict
from twin.effects import EFFECTS, add_effect, effect_value, effects_present
from twin.model import load_spec

SIZES = {
    "dry_friction": 1e-3,
    "static_friction": 2e-3,
    "quadratic_drag": 3e-5,
    "armature": 1e-3,
    "backlash": 0.03,
    "delay": 0.012,
    "deadband": 0.04,
    "sensor_deadzone": 0.3456,
    "sensor_offset": -0.02,
}


def test_registry_has_every_card():
    assert set(SIZES) == set(EFFECTS)
    for effect in EFFECTS.values():
        assert effect.physics and effect.signature and effect.mjcf and effect.unit
        lo, hi = effect.typical_range()
        assert 0 <= lo <= hi


@pytest.mark.parametrize("name", sorted(SIZES))
def test_effect_compiles_round_trips_and_removes(name):
    spec = load_spec()
    add_effect(spec, name, SIZES[name])
    model = spec.compile()
    xml = spec.to_xml()
    plain = mujoco.MjModel.from_xml_string(xml)
    for source in (spec, model, plain, mujoco.MjSpec.from_string(xml)):
        assert effect_value(source, name) == SIZES[name]
    assert [(n, v) for n, _, v in effects_present(spec)] == [(name, SIZES[name])]
    add_effect(spec, name, 2 * SIZES[name])
    assert effect_value(spec, name) == 2 * SIZES[name]
    add_effect(spec, name, 0.0)
    assert effect_value(spec, name) == 0.0
    assert effects_present(spec) == []
    nominal = load_spec().compile()
    back = spec.compile()
    assert back.nq == nominal.nq and back.nu == nominal.nu
    assert np.array_equal(back.body_inertia, nominal.body_inertia)


def test_all_effects_together_keep_keyframes():
    spec = load_spec()
    for name, value in SIZES.items():
        add_effect(spec, name, value)
    model = mujoco.MjModel.from_xml_string(spec.to_xml())
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("down_up").id)
    jid = model.joint("theta2").id
    assert data.qpos[model.jnt_qposadr[jid]] == pytest.approx(-math.pi)
    assert {(n, j) for n, j, _ in effects_present(spec)} == {(n, EFFECTS[n].default_joint) for n in SIZES}


def test_unknown_or_negative_refused():
    spec = load_spec()
    with pytest.raises(ValueError, match="unknown effect"):
        add_effect(spec, "magic", 1.0)
    with pytest.raises(ValueError, match=">= 0"):
        add_effect(spec, "dry_friction", -1.0)
    with pytest.raises(ValueError, match="no joint"):
        add_effect(spec, "dry_friction", 1e-3, joint="theta9")


def _swing(duration: float = 6.0) -> Experiment:
    t = np.arange(round(duration / 0.005) + 1) * 0.005
    return Experiment(
        "swing", "free_swing", t, np.zeros((len(t), 1)), np.tile([-math.pi, math.pi / 4], (len(t), 1)),
        fixed={"theta1": -math.pi},
    )  # fmt: skip


def test_dry_friction_stops_a_free_swing():
    exp = _swing()
    spec = load_spec()
    add_effect(spec, "dry_friction", 2e-3, joint="theta2")
    theta2 = predict(compile_for(spec, exp), [exp])[0][:, 1]
    tail = theta2[-200:]  # last second
    # stuck: MuJoCo's friction constraint is soft and lets the held link creep, here ~1 mrad/s (below one
    # ADC count, 1.5 mrad, per second)
    assert np.ptp(tail) < 1.5e-3
    assert 1e-4 < abs(tail[-1]) < math.pi / 4  # at a finite angle off the bottom, after decaying
    free = predict(compile_for(load_spec(), exp), [exp])[0][-200:, 1]
    assert np.ptp(free) > 1.0  # without it the swing barely decays (b2 = 4e-5)


def _motor(u: np.ndarray) -> Experiment:
    t = np.arange(len(u)) * 0.005
    return Experiment(
        "m", "step", t, u[:, None], np.tile([-math.pi, 0.0], (len(t), 1)), fixed={"theta2": 0.0}
    )


def test_delay_shifts_the_response_by_the_delay():
    u = np.where(np.arange(400) * 0.005 >= 0.5, 0.05, 0.0)
    exp = _motor(u)
    y0 = predict(compile_for(load_spec(), exp), [exp])[0][:, 0]
    for delay in (0.005, 0.01, 0.02):
        spec = load_spec()
        add_effect(spec, "delay", delay)
        y = predict(compile_for(spec, exp), [exp])[0][:, 0]
        errors = [np.abs(y[k:] - y0[: len(y0) - k]).max() for k in range(6)]
        assert int(np.argmin(errors)) == round(delay / 0.005)


def test_backlash_shows_a_dead_time_at_reversal():
    t = np.arange(600) * 0.005
    u = np.where(t < 1.0, 0.05, -0.05)
    exp = _motor(u)
    spec = load_spec()
    add_effect(spec, "backlash", 0.05)
    y = predict(compile_for(spec, exp), [exp])[0][:, 0]
    y0 = predict(compile_for(load_spec(), exp), [exp])[0][:, 0]
    assert np.all(np.isfinite(y))
    diff = y - y0
    # driven forward the link trails the rotor by the gap; after the reversal the rotor turns back through
    # 2 gap before it pushes again, so the reading ends up leading by the gap: hysteresis of 2 gap
    assert np.abs(diff[150:200] + 0.05).max() < 0.01
    assert np.abs(diff[-100:] - 0.05).max() < 0.01


def _chirp_and_swing() -> list[Experiment]:
    """A driven run through both directions and a free swing with link 1 held, 2 s each."""
    t = np.arange(400) * 0.005
    u = 0.4 * np.sin(2 * math.pi * (0.5 + 1.5 * t) * t)
    chirp = Experiment("c", "chirp", t, u[:, None], np.tile([-math.pi + 0.2, 0.3], (len(t), 1)))
    swing = Experiment("s", "free_swing", t, np.zeros((len(t), 1)), np.tile([-math.pi, 1.0], (len(t), 1)),
                       fixed={"theta1": -math.pi})  # fmt: skip
    return [chirp, swing]


@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_experiment_models_skip_unused_stages_without_changing_a_bit(name):
    """compile_for switches off sensors and island discovery (the simulation reads states only,
    one tree is one island): with every effect, on every joint it goes on, the trajectories are
    bitwise those of the model with both on."""
    compared = 0
    for joint in EFFECTS[name].joints:
        spec = load_spec()
        add_effect(spec, name, SIZES[name], joint=joint)
        if name != "dry_friction":  # a second constraint beside the effect's own
            add_effect(spec, "dry_friction", SIZES["dry_friction"], joint="theta2")
        for exp in _chirp_and_swing():
            fast = compile_for(spec, exp)
            assert fast.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_SENSOR
            assert fast.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_ISLAND
            full = compile_for(spec, exp)
            full.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_SENSOR | mujoco.mjtDisableBit.mjDSBL_ISLAND)
            y_fast, y_full = predict(fast, [exp])[0], predict(full, [exp])[0]
            assert np.all(np.isfinite(y_fast))
            np.testing.assert_array_equal(y_fast, y_full, err_msg=f"{name}@{joint}, {exp.kind}")
            compared += 1
    assert compared == 2 * len(EFFECTS[name].joints) >= 2  # both runs on every joint, at least one joint
