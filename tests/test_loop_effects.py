"""The control loop applies the model's non-MJCF effects: the motor dead band and the sensor offset."""

from __future__ import annotations

import math

import numpy as np

from twin.effects import add_effect
from twin.loop import run_loop
from twin.model import Twin, load_spec


class _Constant:
    name = "constant"

    def __init__(self, u: float) -> None:
        self.u = u

    def reset(self) -> None:
        pass

    def step(self, t: float, y: np.ndarray) -> float:
        return self.u

    def internals(self) -> dict[str, float]:
        return {}

    def settings(self) -> dict[str, object]:
        return {"u": self.u}


DOWN = np.array([0.0, 0.0, -math.pi, 0.0, 0.0])


def test_dead_band_swallows_a_small_command() -> None:
    spec = load_spec()
    plain = run_loop(Twin.from_spec(spec), _Constant(0.03), x0=DOWN, duration=0.5)
    add_effect(spec, "deadband", 0.05)
    banded = run_loop(Twin.from_spec(spec), _Constant(0.03), x0=DOWN, duration=0.5)
    # 0.03 of command gives km * 0.03 = 1.2 N m: link 1 turns by tenths of a radian in 0.5 s.
    assert abs(plain.theta[-1, 0] - DOWN[2]) > 0.05
    # Inside the band the motor sees nothing: no torque, and the pendulum stays at rest (up to the
    # round-off of sin(-pi) ~ 1e-16 driving the gravity term).
    assert np.all(banded.x[:, 4] == 0.0)
    assert np.max(np.abs(banded.theta - DOWN[2:4])) < 1e-12


def test_sensor_offset_reaches_the_controller() -> None:
    spec = load_spec()
    add_effect(spec, "sensor_offset", 0.02, joint="theta2")
    result = run_loop(Twin.from_spec(spec), _Constant(0.0), x0=DOWN, duration=0.1)
    np.testing.assert_allclose(result.y[:, 1] - result.theta[:, 1], 0.02, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(result.y[:, 0], result.theta[:, 0])
