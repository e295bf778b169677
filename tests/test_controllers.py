"""Controller design and behaviour on the nominal twin."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from twin.analytic import equilibrium_state, linearize
from twin.controllers import (
    DERIVATIVE_FILTER,
    SEED_OBSERVER_SPEED,
    closed_loop_poles,
    design_cascade,
    design_lqr,
    make_controller,
)
from twin.errors import ControllerError
from twin.loop import TorqueImpulse, run_loop
from twin.model import Twin, load_spec
from twin.parameters import read_identifiable


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin.from_file()


def test_lqr_design_stable_and_observer_faster() -> None:
    design = design_lqr(read_identifiable(load_spec()))
    assert np.max(np.abs(design.E)) < 1
    # observer poles z_obs = z_ctrl**3: every one closer to the origin than its controller pole
    assert np.all(np.abs(design.observer_poles) < np.abs(design.E) + 1e-12)
    ev = np.linalg.eigvals(design.Ad - design.L @ design.C @ design.Ad)
    np.testing.assert_allclose(np.sort(np.abs(ev)), np.sort(np.abs(design.observer_poles)), rtol=1e-6, atol=1e-9)
    seed = design_lqr(read_identifiable(load_spec()), observer_speed=SEED_OBSERVER_SPEED)
    assert np.all(np.abs(seed.observer_poles) > np.abs(seed.E) - 1e-12)  # 8x slower (NOTES erratum 2)


def test_lqr_settles_from_offset_without_saturating(twin: Twin) -> None:
    result = run_loop(twin, make_controller("lqr"), x0=np.array([0, 0, 0.1, 0, 0.0]), duration=5.0)
    assert np.max(np.abs(result.theta[-1])) < 0.01
    late = result.t >= 4.5
    assert np.max(np.abs(result.theta[late])) < 0.01
    assert np.max(np.abs(result.u)) < 1.0


def test_seed_observer_setting_fails_to_stabilize(twin: Twin) -> None:
    result = run_loop(twin, make_controller("lqr", observer_speed=SEED_OBSERVER_SPEED),
                      x0=np.array([0, 0, 0.1, 0, 0.0]), duration=5.0)
    assert np.max(np.abs(result.theta[-1])) > 0.1


def test_pid_sign_convention_and_filter_from_closed_loop_poles() -> None:
    """u = P e - D de/dt with the seed's gains: stable at 5 ms only with a slow derivative filter."""
    params = read_identifiable(load_spec())
    seed = {"kp": (1.0, 2.0), "kd": (0.4, 0.8)}  # P = 1, D = -0.4, omega = 2: kd = -D (1, omega)
    assert np.max(np.abs(closed_loop_poles(params, **seed, N=100.0))) > 1.1  # Simulink's default N
    assert np.max(np.abs(closed_loop_poles(params, **seed, N=DERIVATIVE_FILTER))) < 1
    flipped = {"kp": (1.0, 2.0), "kd": (-0.4, -0.8)}  # the literal u = P e + D de/dt
    assert np.max(np.abs(closed_loop_poles(params, **flipped, N=DERIVATIVE_FILTER))) > 1
    negated = {"kp": (-1.0, -2.0), "kd": (-0.4, -0.8)}  # u = -(P e - D de/dt), e = r - y
    assert np.max(np.abs(closed_loop_poles(params, **negated, N=DERIVATIVE_FILTER))) > 1


def test_cascade_design_is_a_cascade_and_better_damped() -> None:
    params = read_identifiable(load_spec())
    design = design_cascade(params)
    swing = np.max(np.abs(np.linalg.eigvals(linearize(params, equilibrium_state("down_down"))[0]).imag))
    assert design.Kp1 * params.km / params.b1 == pytest.approx(2 * swing)  # inner loop 2x the swing
    assert np.max(np.abs(design.poles)) < 1
    pid = closed_loop_poles(params, kp=(1.0, 2.0), kd=(0.4, 0.8))
    s = np.log(pid[np.abs(pid.imag) > 1e-12].astype(complex)) / 0.005
    assert design.zeta > 2 * np.min(-s.real / np.abs(s))
    built = make_controller("cascade")
    assert built.settings()["Kp1"] == design.Kp1 and built.settings()["Kd2"] == design.Kd2


@pytest.mark.parametrize("name", ["pid", "cascade"])
def test_down_down_controllers_reject_link2_impulse(twin: Twin, name: str) -> None:
    """A 2e-4 N m s tap on link 2 (a 0.036 rad swing): damped without saturating, far faster than free."""
    x0 = np.array([0, 0, -math.pi, 0, 0.0])
    dist = (TorqueImpulse(0.2, 2e-4),)
    controlled = run_loop(twin, make_controller(name), x0=x0, duration=20.0, disturbances=dist)
    free = run_loop(twin, make_controller("none"), x0=x0, duration=20.0, disturbances=dist)
    assert np.max(np.abs(controlled.u)) < 1
    err_c = np.abs(controlled.theta[-400:] - [-math.pi, 0]).max()
    err_f = np.abs(free.theta[-400:] - [-math.pi, 0]).max()
    assert err_c < err_f / 20  # free: decay 0.044 1/s keeps 45% after 18 s; PID decays at >= 0.43 1/s


def test_unknown_controller_and_setting() -> None:
    with pytest.raises(ControllerError, match="unknown controller 'foo'"):
        make_controller("foo")
    with pytest.raises(ControllerError, match="unknown setting"):
        make_controller("pid", Kp1=1.0)



def test_observer_placement_with_a_near_double_pole_at_zero() -> None:
    # Combinations a refit with dry friction reaches on the demo's data (seed 0): link 1's inertia
    # halved makes the fast mode -960 rad/s, the observer's complex pair lands at |z| ~ 1e-5, where
    # YT's robustness iteration does not converge (control.place warns: an error under this suite).
    params = replace(
        read_identifiable(load_spec()),
        P1=0.006092, P2=0.0006183, P3=0.0006268, g1=0.1451, g2=0.07003, b1=5.2397, b2=4.289e-5, tau_e=0.008142,
    )
    d = design_lqr(params, equilibrium="up_up")
    assert np.min(np.abs(d.observer_poles)) < 1e-4
    achieved = np.sort_complex(np.linalg.eigvals(d.Ad - d.L @ d.C @ d.Ad))
    # eigenvector condition ~1e7 times eps: ~1e-9 is what placement can reach
    np.testing.assert_allclose(achieved, np.sort_complex(d.observer_poles), atol=1e-8)
