"""The 5 ms loop: ZOH, saturation, sensors, disturbances, failing controllers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.controllers import make_controller
from twin.errors import ControllerError
from twin.loop import InputStep, TorqueImpulse, parse_disturbance, run_loop
from twin.model import Twin
from twin.sensors import Unwrapper, calibrate_chain, sensor_chain_from_model, voltage
from twin.simulate import simulate


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin.from_file()


class _Schedule:
    name = "schedule"

    def __init__(self, u: np.ndarray) -> None:
        self.u = u
        self.k = 0
        self.seen: list[np.ndarray] = []

    def reset(self) -> None:
        self.k = 0

    def step(self, t: float, y: np.ndarray) -> float:
        self.seen.append(np.array(y))
        value = float(self.u[self.k])
        self.k += 1
        return value

    def internals(self) -> dict[str, float]:
        return {"k": float(self.k)}

    def settings(self) -> dict[str, object]:
        return {}


def test_open_loop_schedule_matches_rollout_simulate(twin: Twin) -> None:
    u = 0.3 * np.sin(np.arange(401) * 0.005 * 5) + 2.0 * (np.arange(401) > 300)  # saturates at the end
    x0 = np.array([0, 0, -math.pi + 0.3, 0.2, 0.0])
    result = run_loop(twin, _Schedule(u), x0=x0, duration=2.0)
    reference = simulate(twin, x0, np.clip(u, -1, 1))
    np.testing.assert_allclose(result.x, reference.x, atol=1e-12)  # same integrator, same ZOH
    assert result.u.max() == 1.0


def test_controller_sees_sensor_readings_not_state(twin: Twin) -> None:
    ctrl = _Schedule(np.zeros(201))
    result = run_loop(twin, ctrl, x0=np.array([0, 0, 0.1, -0.1, 0.0]), duration=1.0, sensor="realistic", seed=1)
    seen = np.array(ctrl.seen)
    np.testing.assert_array_equal(seen, result.y)
    assert 0 < np.max(np.abs(seen - result.theta)) < 0.01  # quantized + noisy, not the truth


def test_disturbances_act(twin: Twin) -> None:
    x0 = np.array([0, 0, -math.pi, 0, 0.0])
    kick = run_loop(twin, make_controller("none"), x0=x0, duration=1.0, disturbances=(TorqueImpulse(0.1, 0.002),))
    assert np.max(np.abs(kick.theta[:, 1])) > 0.05
    assert kick.tau.sum() * 0.005 == pytest.approx(0.002)
    step = run_loop(twin, make_controller("none"), x0=x0, duration=1.0, disturbances=(InputStep(0.5, 0.1),))
    assert np.count_nonzero(step.t >= 0.5) == 101  # the ticks from 0.5 s to 1 s
    assert np.all(step.u_applied[step.t >= 0.5] == 0.1) and np.all(step.u == 0)
    assert parse_disturbance("impulse:1:0.002") == TorqueImpulse(1.0, 0.002)
    with pytest.raises(ValueError, match="disturbance"):
        parse_disturbance("kick:1")


@pytest.mark.parametrize("bad", [RuntimeError("boom"), math.nan])
def test_failing_controller_stops_with_partial_result(twin: Twin, bad: object) -> None:
    class Bad(_Schedule):
        def step(self, t: float, y: np.ndarray) -> float:
            if t >= 0.1:
                if isinstance(bad, Exception):
                    raise bad
                return bad  # type: ignore[return-value]
            return 0.0

    with pytest.raises(ControllerError, match="schedule") as info:
        run_loop(twin, Bad(np.zeros(1)), x0=np.zeros(5), duration=1.0)
    assert len(info.value.result.t) == 20  # type: ignore[attr-defined]


def test_realistic_sensors_match_the_sensor_module(twin: Twin) -> None:
    """The loop's scalar sensor path gives the same voltages and angles as twin.sensors, draw for draw."""
    x0 = np.array([0, 0, -math.pi + 0.4, 0.3, 0.0])
    result = run_loop(twin, _Schedule(0.2 * np.ones(201)), x0=x0, duration=1.0, sensor="realistic", seed=7)
    rng = np.random.default_rng(7)
    chains = [sensor_chain_from_model(twin.model, joint) for joint in ("theta1", "theta2")]
    unwrappers = []
    for chain, start in zip(chains, x0[2:4], strict=True):
        g0, g1 = calibrate_chain(chain, rng=rng)
        unwrappers.append(Unwrapper(g0, g1, vmax=chain.vmax, initial=float(start)))
    assert len(result.theta) == 201  # 1 s of 5 ms ticks, both ends
    for k, theta in enumerate(result.theta):
        v = [float(voltage(c, np.array([q]), rng=rng)[0]) for c, q in zip(chains, theta, strict=True)]
        assert result.v[k].tolist() == v
        assert result.y[k].tolist() == [w.update(vi) for w, vi in zip(unwrappers, v, strict=True)]


def test_overlapping_impulses_on_both_joints(twin: Twin) -> None:
    """Per-tick schedules: overlapping impulses add on their dofs and stop exactly after their width."""
    x0 = np.array([0, 0, -math.pi, 0, 0.0])
    dist = (TorqueImpulse(0.1, 1e-3, "theta1", 0.02), TorqueImpulse(0.11, 2e-4, "theta2", 0.01))
    result = run_loop(twin, make_controller("none"), x0=x0, duration=0.5, disturbances=dist)
    expected = [sum(d.torque(t) for d in dist) for t in result.t]
    assert result.tau.tolist() == expected
    assert result.tau.sum() * 0.005 == pytest.approx(1e-3 + 2e-4)
    single = run_loop(twin, make_controller("none"), x0=x0, duration=0.5, disturbances=dist[:1])
    assert not np.array_equal(single.theta[:, 1], result.theta[:, 1])
    np.testing.assert_array_equal(single.theta[result.t <= 0.11], result.theta[result.t <= 0.11])
