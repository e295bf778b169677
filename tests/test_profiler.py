"""MuJoCo's built-in profiler is off in the project (it costs a third of a step) and changes no result."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from twin.model import Twin, load_spec
from twin.profiler import disable_profiler, enable_profiler, profiler_enabled
from twin.signals import chirp, time_grid
from twin.simulate import simulate


def test_loading_the_twin_switches_the_profiler_off():
    if profiler_enabled() is None:
        pytest.skip("libmujoco's mjcb_time could not be located on this platform")
    assert profiler_enabled() is False
    twin = Twin.from_spec(load_spec())
    data = mujoco.MjData(twin.model)
    mujoco.mj_step(twin.model, data, 10)
    assert data.timer[mujoco.mjtTimer.mjTIMER_STEP].duration == 0.0  # counted, not timed


def test_the_profiler_changes_no_simulated_number():
    twin = Twin.from_spec(load_spec())
    t = time_grid(2.0)
    u = chirp(t, amplitude=0.3)
    x0 = np.array([0.0, 0.0, -math.pi + 0.5, 0.3, 0.0])
    off = simulate(twin, x0, u).x
    enable_profiler()
    try:
        assert profiler_enabled() is not False
        on = simulate(twin, x0, u).x
    finally:
        assert disable_profiler() or profiler_enabled() is None
    np.testing.assert_array_equal(on, off)
