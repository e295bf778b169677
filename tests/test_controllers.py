"""Controller design and behaviour on the nominal twin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.controllers import SEED_OBSERVER_SPEED, design_lqr, make_controller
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


@pytest.mark.parametrize("name", ["pid", "cascade"])
def test_down_down_controllers_reject_link2_impulse(twin: Twin, name: str) -> None:
    x0 = np.array([0, 0, -math.pi, 0, 0.0])
    dist = (TorqueImpulse(0.2, 0.002),)
    controlled = run_loop(twin, make_controller(name), x0=x0, duration=20.0, disturbances=dist)
    free = run_loop(twin, make_controller("none"), x0=x0, duration=20.0, disturbances=dist)
    err_c = np.abs(controlled.theta[-400:] - [-math.pi, 0]).max()
    err_f = np.abs(free.theta[-400:] - [-math.pi, 0]).max()
    assert err_c < err_f / 2  # the uncontrolled swing (b2 tiny) is still large after 20 s


def test_unknown_controller_and_setting() -> None:
    with pytest.raises(ControllerError, match="unknown controller 'foo'"):
        make_controller("foo")
    with pytest.raises(ControllerError, match="unknown setting"):
        make_controller("pid", Kp1=1.0)
