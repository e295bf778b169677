"""Effect shapes (twin.shapes) and the shape step of improve (identification.diagnosis.shape_step)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from identification.diagnosis import shape_step as step_module
from identification.diagnosis.candidate import shape_parameter
from identification.diagnosis.noise import Scores
from identification.diagnosis.refit import Data, Refit
from identification.experiments import Experiment
from twin.effects import add_effect
from twin.errors import ModelError, ParameterError
from twin.model import load_spec
from twin.parameters import to_xml
from twin.shapes import (
    copy_shapes,
    set_shape,
    shape_of,
    shape_range,
    shape_value,
    shapes_present,
    timestep_for,
    with_timestep,
)

ROTOR = shape_of("backlash", "rotor")


def _gapped(gap: float = 0.03) -> mujoco.MjSpec:
    spec = load_spec()
    add_effect(spec, "backlash", gap, joint="theta1")
    return spec


def _axis_total(spec: mujoco.MjSpec) -> float:
    return float(spec.body("link1").inertia[1]) + shape_value(spec, ROTOR, joint="theta1")


def test_the_rotor_moves_inertia_between_motor_and_link_at_a_constant_total():
    spec = _gapped()
    total, armature = _axis_total(spec), float(spec.joint("theta1").armature)
    start = shape_value(spec, ROTOR, joint="theta1")
    set_shape(spec, ROTOR, 0.9 * start + 0.1 * shape_range(spec, ROTOR, joint="theta1")[1], joint="theta1")
    assert _axis_total(spec) == pytest.approx(total, rel=1e-12)
    assert float(spec.joint("theta1").armature) - armature == pytest.approx(shape_value(spec, ROTOR, joint="theta1") - start)
    add_effect(spec, "backlash", 0.0, joint="theta1")  # the gap closed: the rigid drive exactly
    shipped = load_spec()
    assert np.asarray(spec.body("link1").inertia)[1] == pytest.approx(np.asarray(shipped.body("link1").inertia)[1], rel=1e-12)
    assert float(spec.joint("theta1").armature) == pytest.approx(float(shipped.joint("theta1").armature), abs=1e-15)


def test_a_rotor_lighter_than_rk4_allows_names_the_timestep_it_needs():
    spec = _gapped()
    lo, hi = shape_range(spec, ROTOR, joint="theta1")
    b, h = float(spec.joint("theta1").damping[0]), float(spec.option.timestep)
    assert lo == pytest.approx(b * h / 2.0)  # the RK4 margin b h / r <= 2 of twin.effects
    with pytest.raises(ModelError, match=r"backlash\.rotor@theta1 = 0\.003 .* needs a timestep of 0\.0008333"):
        set_shape(spec, ROTOR, 0.003, joint="theta1")
    with pytest.raises(ModelError, match="outside"):
        set_shape(spec, ROTOR, 1.01 * hi, joint="theta1")
    assert timestep_for(spec, ROTOR, 0.003, joint="theta1") == pytest.approx(h / 3)  # b h / (2 r) = 2.2: k = 3
    with_timestep(spec, timestep_for(spec, ROTOR, 0.003, joint="theta1"))
    set_shape(spec, ROTOR, 0.003, joint="theta1")
    assert shape_value(spec, ROTOR, joint="theta1") == 0.003


def test_rk4_needs_the_finer_timestep_for_a_light_rotor():
    """The bound is the integrator's: a rotor at b h / r = 3.5 is past RK4's real-axis limit 2.785
    at the model's step h (its damping pole's amplification |R(-3.5)| = 2.7 a step) and inside it
    at h / 2 (1.75), where it decays. Drive and link start together at 1 rad/s: a damped rotor
    never exceeds that, and even an elastic knock from the heavier link could at most double it;
    beyond 2 rad/s the integrator made the energy."""
    spec = _gapped()
    b, h = float(spec.joint("theta1").damping[0]), float(spec.option.timestep)
    fine = spec.copy()
    with_timestep(fine, h / 2)
    set_shape(fine, ROTOR, b * h / 3.5, joint="theta1")
    coarse = fine.copy()
    coarse.option.timestep = h  # bypasses set_shape's check: the pole outside RK4's region
    peaks = []
    for s in (fine, coarse):
        m = s.compile()
        d = mujoco.MjData(m)
        dof = m.joint("theta1").dofadr[0]  # the rotor
        d.qvel[dof] = 1.0
        peak = 0.0
        for _ in range(round(0.05 / m.opt.timestep)):
            mujoco.mj_step(m, d)
            peak = max(peak, abs(float(d.qvel[dof])))
        peaks.append((peak, int(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)))
    assert peaks[0][0] <= 1.0 and peaks[0][1] == 0
    assert peaks[1][0] > 2.0 or peaks[1][1] > 0


STRIBECK, DEFLECTION = shape_of("static_friction", "stribeck"), shape_of("static_friction", "deflection")


def _stiction(fs: float = 1e-3) -> mujoco.MjSpec:
    spec = load_spec()
    add_effect(spec, "static_friction", fs, joint="theta2")
    return spec


def test_a_static_frictions_shape_is_kept_by_a_new_breakaway_and_in_the_mjcf():
    spec = _stiction()
    assert (shape_value(spec, STRIBECK, joint="theta2"), shape_value(spec, DEFLECTION, joint="theta2")) == pytest.approx((0.1, 0.02))
    set_shape(spec, STRIBECK, 0.3, joint="theta2")
    set_shape(spec, DEFLECTION, 0.05, joint="theta2")
    add_effect(spec, "static_friction", 2e-3, joint="theta2")  # a refit's new size
    again = mujoco.MjSpec.from_string(to_xml(spec))
    m = again.compile()
    act = m.actuator("static_friction_theta2")
    assert act.biasprm[3:6] == pytest.approx([1e-3, 2e-3, 0.3])  # Coulomb Fs / 2, breakaway, Stribeck velocity
    assert act.dynprm[5] == pytest.approx(2e-3 / 0.05)  # bristle stiffness Fs / deflection
    assert [(s.name, v) for s, _, v in shapes_present(again)] == [("stribeck", pytest.approx(0.3)), ("deflection", pytest.approx(0.05))]


def test_stiffer_bristles_name_the_timestep_they_need_and_a_stribeck_velocity_none():
    spec = _stiction()
    h = float(spec.option.timestep)
    assert shape_range(spec, DEFLECTION, joint="theta2") == pytest.approx((8.0 * h, 0.2))  # the library's 0.02 at 2.5 ms
    with pytest.raises(ModelError, match=r"deflection@theta2 = 0\.005 .* needs a timestep of 0\.000625"):
        set_shape(spec, DEFLECTION, 0.005, joint="theta2")
    assert timestep_for(spec, DEFLECTION, 0.005, joint="theta2") == pytest.approx(h / 4)
    assert timestep_for(spec, STRIBECK, 0.011, joint="theta2") == h
    with pytest.raises(ModelError, match="outside"):
        set_shape(spec, STRIBECK, 2.0, joint="theta2")
    with pytest.raises(ModelError, match="no static_friction on 'theta1'"):
        shape_value(spec, STRIBECK, joint="theta1")


def test_rk4_needs_the_finer_timestep_for_stiff_bristles():
    """Bristles of 0.005 rad deflection relax at up to 2 |v| / 0.005 = 2400 /s for link 2 at 6 rad/s:
    2400 h = 6 at h = 2.5 ms, past RK4's 2.785, and 1.5 at h / 4, inside it. The LuGre friction
    never exceeds the breakaway Fs where the bristle state is integrated stably; twice Fs is the
    integrator's making."""
    peaks = []
    for k in (4, 1):
        spec = _stiction()
        h = float(spec.option.timestep)
        with_timestep(spec, h / 4)
        set_shape(spec, DEFLECTION, 0.005, joint="theta2")
        spec.option.timestep = h / k  # k = 1 bypasses set_shape's check: the state outside RK4's region
        m = spec.compile()
        d = mujoco.MjData(m)
        d.qvel[m.joint("theta2").dofadr[0]] = 6.0
        force = 0.0
        for _ in range(round(0.2 / m.opt.timestep)):
            mujoco.mj_step(m, d)
            force = max(force, abs(float(d.actuator_force[m.actuator("static_friction_theta2").id])))
        peaks.append(force)
    assert peaks[0] <= 1e-3 * (1 + 1e-6)
    assert peaks[1] > 2e-3


def test_with_timestep_rewrites_a_delays_ring_buffer():
    spec = _gapped()
    add_effect(spec, "delay", 0.012, joint="motor")
    n = int(spec.actuator("motor").nsample)
    with_timestep(spec, float(spec.option.timestep) / 2)
    assert int(spec.actuator("motor").nsample) == pytest.approx(2 * n - 2, abs=1)
    with pytest.raises(ModelError, match="at most"):
        with_timestep(spec, 1.0)


def test_copy_shapes_carries_timestep_and_rotor_to_a_model_with_the_effect():
    src = _gapped()
    with_timestep(src, float(src.option.timestep) / 3)
    set_shape(src, ROTOR, 0.003, joint="theta1")
    dst = _gapped(0.02)
    copy_shapes(src, dst)
    assert float(dst.option.timestep) == float(src.option.timestep)
    assert shape_value(dst, ROTOR, joint="theta1") == pytest.approx(0.003)
    plain = load_spec()
    copy_shapes(src, plain)  # no backlash there: only the timestep
    assert shapes_present(plain) == []


def test_a_shape_parameter_is_bounded_by_what_the_model_simulates():
    spec = _gapped()
    p = shape_parameter(spec, "backlash.rotor@theta1")
    assert (p.lower, p.upper) == pytest.approx(shape_range(spec, ROTOR, joint="theta1"))
    with pytest.raises(ParameterError):
        p.apply(spec.copy(), p.lower / 2)
    with pytest.raises(ModelError, match=r"expected EFFECT\.NAME@JOINT"):
        shape_parameter(spec, "backlash@theta1")
    with pytest.raises(ModelError, match="no backlash"):
        shape_parameter(load_spec(), "backlash.rotor@theta1")


# -- the shape step's rule, on synthetic refits -------------------------------------------------


def _scores(mse: float, n: int = 20000) -> Scores:
    return Scores(chi2=mse * n, n=n, tau=1.0, mean_nrmse=0.01, nrmse={})


def _refit(mse: float, spec: mujoco.MjSpec) -> Refit:
    from twin.parameters import to_xml

    return Refit(added=None, value=math.nan, stderr=math.nan, effects=(), parameters={}, prior_z={}, ratio={},
                 train=_scores(mse), test=_scores(mse), cost=_scores(mse).chi2, xml=to_xml(spec),
                 shapes=tuple((s.label(j), v) for s, j, v in shapes_present(spec)),
                 timestep=float(spec.option.timestep))  # fmt: skip


def _data() -> Data:
    t = np.arange(0, 0.1, 0.005)
    e = Experiment(name="a", kind="other", t=t, u=np.zeros((len(t), 1)), y=np.zeros((len(t), 2)))
    return Data((e,), (e,), {"theta1": 1e-3, "theta2": 1e-3})


def _step(monkeypatch, results):
    """shape_step with the refits replaced by ``results`` in order, one per start: (mse, rotor),
    rotor None for a refit with the shape held and "bound" for the least the timestep allows."""
    calls = []

    def fake(model, starts, data, **_):
        out = []
        for label, spec in starts:
            spec = spec.copy()
            mse, rotor = results[len(calls)]
            assert (rotor is None) == (label is None)
            if rotor is not None:
                lo = shape_range(spec, ROTOR, joint="theta1")[0]
                set_shape(spec, ROTOR, lo if rotor == "bound" else rotor, joint="theta1")
            calls.append(float(spec.option.timestep))
            out.append(_refit(mse, spec))
        return out

    monkeypatch.setattr(step_module, "_refits", fake)
    joint = _refit(1.10, _gapped())
    kept, fits = step_module.shape_step(joint, ("backlash", "theta1"), _data(), reference=load_spec(), priors=None,
                                        max_nfev=1, executor=None, stated_priors=False)  # fmt: skip
    return kept, fits, calls


def test_a_shape_the_test_does_not_need_is_held(monkeypatch):
    # LR = 20000 ln(1.08 / 1.0799) = 0.19 < 9.0 against the held refit of the same budget, although
    # 20000 ln(1.10 / 1.0799) = 370 against the model both started from
    kept, fits, calls = _step(monkeypatch, [(1.08, None), (1.0799, 0.008)])
    assert len(fits) == 1 and not fits[0].kept and len(calls) == 2
    assert dict(kept.shapes)["backlash.rotor@theta1"] == pytest.approx(0.006668975)
    assert kept.train.mse == pytest.approx(1.08)  # the held refit: the same structure, lower cost


def test_a_shape_on_its_integrator_bound_is_refitted_at_finer_steps_while_the_test_passes(monkeypatch):
    # on the bound at h (LR 953 against held), again at h / 2 (LR 1000), inside at h / 3 (LR 1026)
    kept, fits, calls = _step(monkeypatch, [(1.10, None), (1.05, "bound"), (1.0, "bound"), (0.95, 0.003)])
    h = 0.0025
    assert calls == pytest.approx([h, h, h / 2, h / 3])
    assert fits[0].kept and not fits[0].on_bound and fits[0].timestep == pytest.approx(h / 3)
    assert kept.timestep == pytest.approx(h / 3) and dict(kept.shapes)["backlash.rotor@theta1"] == pytest.approx(0.003)


def test_a_finer_step_the_test_does_not_need_keeps_the_coarser_fit_on_its_bound(monkeypatch):
    # h / 2 on its bound again (LR 1.9 against the h fit), h / 3 inside it (LR 3.8): neither passes
    kept, fits, calls = _step(monkeypatch, [(1.10, None), (1.05, "bound"), (1.0499, "bound"), (1.0498, 0.004)])
    assert len(calls) == 4 and fits[0].kept and fits[0].on_bound and fits[0].timestep == pytest.approx(0.0025)
    assert kept.timestep == pytest.approx(0.0025)


def test_a_rotor_lighter_than_the_library_allows_is_found_at_a_finer_step(monkeypatch):
    """The library's rotor is the least RK4 simulates at h: free at h the fit can only stay on
    that bound (LR 0.18); at h / 2 it moves below it and passes (LR 1906 against the held refit)."""
    kept, fits, calls = _step(monkeypatch, [(1.10, None), (1.0999, "bound"), (1.0, 0.004)])
    assert calls == pytest.approx([0.0025, 0.0025, 0.00125])
    assert fits[0].kept and not fits[0].on_bound and fits[0].value == pytest.approx(0.004)
    assert kept.timestep == pytest.approx(0.00125)


def test_the_finest_step_ends_the_refinement(monkeypatch):
    results = [(1.10, None)] + [(1.05 - 0.02 * k, "bound") for k in range(step_module.FINEST)]
    kept, fits, calls = _step(monkeypatch, results)
    assert len(calls) == step_module.FINEST + 1 and fits[0].on_bound
    assert kept.timestep == pytest.approx(0.0025 / step_module.FINEST)
