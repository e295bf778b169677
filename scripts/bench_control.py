"""Benchmark of the control loop, its MCAP logging and replay; LQR / PID figures beside the seed's.

Run: python scripts/bench_control.py   (prints figures; pin to one core with `taskset -c 0`)
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from twin.cmd_control import disturbance_figures, summarize
from twin.controllers import SEED_OBSERVER_SPEED, make_controller
from twin.logging import LoopLogger
from twin.loop import TorqueImpulse, run_loop
from twin.model import Twin
from twin.replay import replay_log

SEED_TABLE5 = {"theta1": (0.0, 5.7), "theta2": (2.39, 8.4)}


def _timed(twin: Twin, duration: float, logger: LoopLogger | None) -> float:
    start = time.perf_counter()
    run_loop(twin, make_controller("lqr"), x0=np.array([0, 0, 0.1, 0, 0.0]), duration=duration, logger=logger)
    return time.perf_counter() - start


def main() -> int:
    twin = Twin.from_file()
    duration = 60.0
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        plain = min(_timed(twin, duration, None) for _ in range(2))
        logged = min(_timed(twin, duration, LoopLogger(path)) for _ in range(2))
        size = os.path.getsize(path)
        start = time.perf_counter()
        replay_log(path, mode="open")
        replay_open = time.perf_counter() - start
        start = time.perf_counter()
        replay_log(path, mode="closed")
        replay_closed = time.perf_counter() - start
    print(f"closed-loop LQR, {duration:.0f} s simulated (one process):", file=sys.stderr)
    print(f"  real-time factor without logging: {duration / plain:.0f}x")
    print(f"  real-time factor with full MCAP logging: {duration / logged:.0f}x (target >= 100x)")
    print(f"  logging overhead: {100 * (logged / plain - 1):.0f}% (target <= 20%)")
    print(f"  file size: {size / 1e6:.2f} MB per simulated minute")
    print(f"  replay of a 60 s log: open loop {replay_open:.2f} s, closed loop {replay_closed:.2f} s")

    for speed, label in ((3.0, "observer 3x faster (default)"), (SEED_OBSERVER_SPEED, "seed's eig/8 (8x slower)")):
        r = run_loop(twin, make_controller("lqr", observer_speed=speed), x0=np.array([0, 0, 0.1, 0, 0.0]), duration=5)
        s = summarize(r, "up_up")
        print(f"LQR from 0.1 rad, {label}: settled (|theta| < 0.01) at {s['settled_within_0.01_rad_at_s']} s, "
              f"final error {s['final_error_rad']:.2e} rad, peak |u| {s['peak_abs_u']:.3f}")

    x0 = np.array([0, 0, -math.pi, 0, 0.0])
    dist = (TorqueImpulse(0.5, 0.002),)
    for name in ("pid", "cascade"):
        fig = disturbance_figures(twin, name, disturbances=dist, duration=20.0, x0=x0)
        r = run_loop(twin, make_controller(name), x0=x0, duration=20.0, disturbances=dist)
        print(f"{name}, impulse 0.002 N m s on link 2 at down-down: peak |u| {np.max(np.abs(r.u)):.3f}")
        for joint, row in fig.items():
            seed_os, seed_st = SEED_TABLE5[joint]
            print(f"  {joint}: overshoot {row['overshoot_pct']:.2f}% (seed {seed_os}%), settling "
                  f"{row['settling_pct']:.1f}% of uncontrolled {row['uncontrolled_settling_s']:.1f} s (seed {seed_st}%)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
