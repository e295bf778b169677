"""Benchmark of the control loop, its MCAP logging and replay; LQR / PID / cascade figures beside the seed's.

Run: taskset -c 0 python scripts/bench_control.py   (one core; add --quick to skip the control table)

Times are CPU seconds of this process (time.process_time), the minimum over ``--repeat`` interleaved runs, so
other jobs on the machine disturb them less than wall time; the load average is printed with them.
Real-time factor = simulated seconds / CPU seconds. The per-tick breakdown times each part on its
own: physics alone (two RK4 mj_step per 5 ms tick), the loop with u = 0 and no logging, then the
LQR controller, then logging; the logging share is split into the tick() calls (by difference),
the formatting of the messages and their records, and chunk compression + CRC + write.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np

from twin.cmd_control import disturbance_figures, summarize
from twin.controllers import SEED_OBSERVER_SPEED, make_controller
from twin.logging import LoopLogger, _Mcap
from twin.loop import InputStep, TorqueImpulse, run_loop
from twin.model import Twin
from twin.replay import replay_log

SEED_TABLE5 = {"theta1": (0.0, 5.7), "theta2": (2.39, 8.4)}  # overshoot %, settling % of uncontrolled
X0_UP = np.array([0, 0, 0.1, 0, 0.0])


def _cpu(fn: Callable[[], object], repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        start = time.process_time()
        fn()
        best = min(best, time.process_time() - start)
    return best


def _per_call(fn: Callable[[int], object], n: int = 20000) -> float:
    start = time.process_time()
    for i in range(n):
        fn(i)
    return (time.process_time() - start) / n


def _logging_parts(twin: Twin, path: Path, duration: float) -> dict[str, float]:
    """CPU us per tick spent in the once-per-chunk parts of LoopLogger (timers wrap those calls)."""
    spent = {"packing the records": 0.0, "chunk compression + CRC + write": 0.0}
    wrapped = ((LoopLogger, "write", "packing the records"),
               (_Mcap, "_write_chunk", "chunk compression + CRC + write"))
    originals = []
    for cls, attr, label in wrapped:
        original = getattr(cls, attr)
        originals.append((cls, attr, original))

        def timed(*args: object, _f: Callable[..., object] = original, _label: str = label, **kw: object) -> object:
            start = time.process_time()
            try:
                return _f(*args, **kw)
            finally:
                spent[_label] += time.process_time() - start

        setattr(cls, attr, timed)
    try:
        run_loop(twin, make_controller("lqr"), x0=X0_UP, duration=duration, logger=LoopLogger(path))
    finally:
        for cls, attr, original in originals:
            setattr(cls, attr, original)
    n_ticks = round(duration / 0.005) + 1
    spent["packing the records"] -= spent["chunk compression + CRC + write"]  # _write_chunk runs inside write
    return {k: v * 1e6 / n_ticks for k, v in spent.items()}


def _logger_alone(twin: Twin, path: Path, duration: float, repeat: int) -> float:
    """CPU us per tick of LoopLogger fed one LQR run's recorded ticks in the loop's batches, min of ``repeat``:
    no physics in between, so less noisy than the in-loop difference."""
    lqr = make_controller("lqr")
    kept: dict[str, object] = {}

    class Keeping(LoopLogger):
        def start(self, **kw: object) -> None:  # type: ignore[override]
            kept["start"] = kw
            super().start(**kw)  # type: ignore[arg-type]

        def write(self, **kw: object) -> None:  # type: ignore[override]
            kept["lists"] = {k: v for k, v in kw.items() if k not in ("start", "stop")}
            super().write(**kw)  # type: ignore[arg-type]

    run_loop(twin, lqr, x0=X0_UP, duration=duration, logger=Keeping(path))
    lists = kept["lists"]
    n = len(lists["x"])  # type: ignore[index]

    def feed() -> None:
        logger = LoopLogger(path)
        logger.start(**kept["start"])  # type: ignore[arg-type]
        for k0 in range(0, n, logger.batch):
            logger.write(**lists, start=k0, stop=min(n, k0 + logger.batch))  # type: ignore[arg-type]
        logger.close()

    return _cpu(feed, repeat) * 1e6 / n


def speed_timings(twin: Twin, duration: float, repeat: int) -> dict[str, float]:
    """CPU seconds of each loop variant (min of ``repeat`` interleaved runs), log size, replay, logging parts."""
    n_ticks = round(duration / 0.005) + 1
    model = twin.model
    data = mujoco.MjData(model)

    def physics() -> None:
        twin.set_state(data, X0_UP)
        for _ in range(n_ticks - 1):
            mujoco.mj_step(model, data, 2)

    # designed once, outside the timings (run_loop resets them): the LQR design (~0.2 s) is no part
    # of the per-tick cost, and inside it would be ~15 us a tick of a 60 s run's un-logged loop time
    zero, lqr = make_controller("none"), make_controller("lqr")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        configs = {
            "physics": physics,
            "zero": lambda: run_loop(twin, zero, x0=X0_UP, duration=duration),
            "lqr": lambda: run_loop(twin, lqr, x0=X0_UP, duration=duration),
            "log": lambda: run_loop(twin, lqr, x0=X0_UP, duration=duration, logger=LoopLogger(path)),
            "log_notf": lambda: run_loop(twin, lqr, x0=X0_UP, duration=duration,
                                         logger=LoopLogger(path, tf_rate=1e-6)),
        }
        best = dict.fromkeys(configs, math.inf)
        for _ in range(repeat):  # interleaved, so that every figure sees the same mix of machine load
            for name, fn in configs.items():
                best[name] = min(best[name], _cpu(fn, 1))
        run_loop(twin, lqr, x0=X0_UP, duration=duration, logger=LoopLogger(path))
        best["size"] = os.path.getsize(path)
        best["open"] = _cpu(lambda: replay_log(path, mode="open"), 1)
        best["closed"] = _cpu(lambda: replay_log(path, mode="closed"), 1)
        best["parts"] = _logging_parts(twin, Path(tmp) / "parts.mcap", duration)  # type: ignore[assignment]
        best["alone"] = _logger_alone(twin, Path(tmp) / "alone.mcap", duration, repeat)
    best["duration"], best["n_ticks"], best["repeat"] = duration, n_ticks, repeat
    return best


def print_speed(b: dict[str, float]) -> None:
    duration, n_ticks, repeat = b["duration"], b["n_ticks"], b["repeat"]
    t_phys, t_zero, t_lqr, t_log, t_log_notf = (b[k] for k in ("physics", "zero", "lqr", "log", "log_notf"))
    parts: dict[str, float] = b["parts"]  # type: ignore[assignment]
    per = 1e6 / n_ticks
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; CPU time, min of {repeat:.0f} runs, "
          f"{duration:.0f} s simulated = {n_ticks:.0f} ticks")
    print(f"  physics alone (2 x RK4 mj_step per tick): {t_phys * per:6.1f} us/tick -> at most {duration / t_phys:.0f}x")
    print(f"  loop, u = 0, no logging:                  {t_zero * per:6.1f} us/tick "
          f"(loop body {(t_zero - t_phys) * per:.1f} us)")
    print(f"  loop, LQR + observer, no logging:         {t_lqr * per:6.1f} us/tick "
          f"(controller {(t_lqr - t_zero) * per:.1f} us) -> real-time factor {duration / t_lqr:.0f}x")
    print(f"  loop, LQR, full MCAP logging:             {t_log * per:6.1f} us/tick "
          f"(logging {(t_log - t_lqr) * per:.1f} us) -> real-time factor {duration / t_log:.0f}x (target >= 100x)")
    print(f"  logging overhead: {100 * (t_log / t_lqr - 1):.0f}% of the un-logged loop (target <= 20%); without /tf "
          f"{100 * (t_log_notf / t_lqr - 1):.0f}%")
    log_us = (t_log - t_lqr) * per
    print(f"  logging per tick: {log_us:.1f} us = start, close and the loop's hand-over "
          f"{log_us - sum(parts.values()):.1f} us (by difference)"
          " + " + " + ".join(f"{name} {us:.1f} us" for name, us in parts.items()))
    print(f"  the logger alone, fed the recorded ticks of one run in its batches: {b['alone']:.1f} us/tick")
    print(f"  file size: {b['size'] / 1e6 * 60 / duration:.2f} MB per simulated minute")
    print(f"  replay of a {duration:.0f} s log (CPU s, read included): open loop {b['open']:.2f} s, "
          f"closed loop {b['closed']:.2f} s")


def speed(twin: Twin, duration: float, repeat: int) -> None:
    print_speed(speed_timings(twin, duration, repeat))


def speed_rows(b: dict[str, float], command: str) -> list[dict[str, str]]:
    """Table rows (figure, command, value, target) of the speed figures."""
    duration, per = b["duration"], 1e6 / b["n_ticks"]
    t_lqr, t_log = b["lqr"], b["log"]
    alone_share = 100 * b["alone"] / (t_lqr * per)

    def row(figure: str, value: str, target: str = "") -> dict[str, str]:
        return {"figure": figure, "command": command, "value": value, "target": target}

    return [
        row(f"closed-loop LQR, full MCAP logging, one core, {duration:g} s", f"{duration / t_log:.0f}x real time "
            f"({t_log * per:.1f} us/tick)", ">= 100x"),
        row("closed-loop LQR, no logging", f"{duration / t_lqr:.0f}x real time ({t_lqr * per:.1f} us/tick)"),
        row("logging overhead in the loop (difference of minima)", f"{100 * (t_log / t_lqr - 1):.0f}%", "<= 20%"),
        row("the logger alone, fed one run's recorded ticks", f"{b['alone']:.1f} us/tick = {alone_share:.0f}% "
            "of the un-logged loop", "<= 20%"),
        row("log size", f"{b['size'] / 1e6 * 60 / duration:.2f} MB per simulated minute"),
        row(f"replay of a {duration:g} s log, CPU", f"open loop {b['open']:.2f} s, closed loop {b['closed']:.2f} s"),
    ]


def control_figures(twin: Twin) -> list[dict[str, str]]:
    """LQR settling and disturbance rejection at down-down (seed Table 5's measures) as table rows."""
    command = "python scripts/bench_control.py"
    rows = []
    for speed_, label in ((3.0, "observer 3x faster (default)"), (SEED_OBSERVER_SPEED, "seed's eig/8 (8x slower)")):
        r = run_loop(twin, make_controller("lqr", observer_speed=speed_), x0=X0_UP, duration=5)
        s = summarize(r, "up_up")
        settled = s["settled_within_0.01_rad_at_s"]
        at = f"at {settled} s" if settled is not None and math.isfinite(settled) else "never"
        rows.append({"figure": f"LQR from 0.1 rad, {label}", "command": command,
                     "value": f"|theta| < 0.01 rad {at}, final error "
                              f"{s['final_error_rad']:.2e} rad, peak |u| {s['peak_abs_u']:.3f}",
                     "target": "settles" if speed_ == 3.0 else ""})
    x0 = np.array([0, 0, -math.pi, 0, 0.0])
    cases = (("2e-4 N m s tap on link 2", (TorqueImpulse(0.5, 2e-4),)),
             ("0.002 step on the motor input", (InputStep(0.5, 0.002),)))
    seed = "; ".join(f"{j} {o}% / {st}%" for j, (o, st) in SEED_TABLE5.items())
    for label, dist in cases:
        for name in ("pid", "cascade"):
            fig = disturbance_figures(twin, name, disturbances=dist, duration=20.0, x0=x0)
            r = run_loop(twin, make_controller(name), x0=x0, duration=20.0, disturbances=dist)
            cells = "; ".join(f"{joint} {row['overshoot_pct']:.1f}% / {row['settling_pct']:.1f}%"
                              for joint, row in fig.items())
            rows.append({"figure": f"{name} at down-down, {label}: overshoot / 2% settling time as % of "
                                   "the uncontrolled one",
                         "command": command,
                         "value": f"{cells}; peak |u| {np.max(np.abs(r.u)):.3f}",
                         "target": f"(seed Table 5, a push by hand: {seed})"})
    return rows


def control_table(twin: Twin) -> None:
    for row in control_figures(twin):
        print(f"{row['figure']}: {row['value']} {row['target']}")


def measure(*, quick: bool = False) -> list[dict[str, str]]:
    """This benchmark's figures as table rows; ``quick``: a 5 s run, one repeat, no control table."""
    duration, repeat = (5.0, 1) if quick else (60.0, 3)
    twin = Twin.from_file()
    command = "python scripts/bench_control.py" + (" --duration 5 --repeat 1 --quick" if quick else "")
    rows = speed_rows(speed_timings(twin, duration, repeat), command)
    return rows if quick else rows + control_figures(twin)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds per timed run")
    p.add_argument("--repeat", type=int, default=3, help="runs per figure (the minimum is kept)")
    p.add_argument("--quick", action="store_true", help="speed figures only")
    args = p.parse_args()
    twin = Twin.from_file()
    speed(twin, args.duration, args.repeat)
    if not args.quick:
        control_table(twin)
    return 0


if __name__ == "__main__":
    sys.exit(main())
