"""The 5 ms loop: ZOH, saturation, sensors, disturbances, failing controllers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.controllers import make_controller
from twin.errors import ControllerError
from twin.loop import InputStep, TorqueImpulse, parse_disturbance, run_loop
from twin.model import Twin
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
