"""Twin speed on one core at the model's timestep, beside raw mj_step and the analytic model.

Prints, for one open-loop chirp run from down-down (default 20 s of simulated time, 5 ms samples):
- twin.simulate (mujoco.rollout, one MjData so one thread, plus the named-state read-back):
  real-time factor and microseconds per physics step;
- mujoco.rollout alone (no read-back), with MuJoCo's profiler off (as everywhere in the project,
  twin/profiler.py) and with the Python bindings' default profiler clock on, timed interleaved;
- a Python loop of mj_step (ctrl set once per 5 ms sample);
- twin.analytic.simulate (DOP853, rtol 1e-11, the cross-check's reference) on the same run.
Each figure is the best of --repeat runs (wall clock, time.perf_counter). Run:

    python scripts/bench_twin.py [--model PATH] [--duration 20] [--repeat 5]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout

from twin import analytic
from twin.model import Twin, load_spec
from twin.parameters import read_identifiable
from twin.profiler import disable_profiler, enable_profiler, profiler_enabled
from twin.signals import chirp, time_grid
from twin.simulate import simulate, substeps

TARGET_RTF = 150.0


def _best(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def _cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return platform.processor() or "unknown"
    for line in out.splitlines():
        if line.startswith("Model name:"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--analytic-duration", type=float, default=2.0,
                        help="simulated seconds for the (slow) analytic reference")
    args = parser.parse_args(argv)

    spec = load_spec(args.model)
    twin = Twin.from_spec(spec, source=args.model or "model/rotpend.xml")
    model = twin.model
    h_phys = model.opt.timestep
    n_sub = substeps(twin)
    t = time_grid(args.duration)
    u = chirp(t, amplitude=0.3)
    x0 = np.array([0.0, 0.0, -math.pi + 0.5, 0.3, 0.0])
    sim_time = float(t[-1])
    nsteps = (len(u) - 1) * n_sub

    data = mujoco.MjData(model)
    simulate(twin, x0, u, data=data)  # warm-up
    t_twin = _best(lambda: simulate(twin, x0, u, data=data), args.repeat)

    twin.set_state(data, x0, u=float(u[0]))
    initial = twin.initial_state_vector(data)[None]
    control = np.repeat(u[:-1], n_sub).reshape(1, -1, 1)
    rollout.rollout(model, data, initial, control)
    t_rollout = t_profiled = math.inf
    for _ in range(args.repeat):
        t_rollout = min(t_rollout, _best(lambda: rollout.rollout(model, data, initial, control), 1))
        enable_profiler()
        t_profiled = min(t_profiled, _best(lambda: rollout.rollout(model, data, initial, control), 1))
        disable_profiler()

    aid = twin.actuator_id

    def step_loop() -> None:
        twin.set_state(data, x0, u=float(u[0]))
        for k in range(len(u) - 1):
            data.ctrl[aid] = u[k]
            for _ in range(n_sub):
                mujoco.mj_step(model, data)

    t_loop = _best(step_loop, args.repeat)

    p = read_identifiable(spec)
    ta = time_grid(args.analytic_duration)
    ua = chirp(ta, amplitude=0.3)
    t_analytic = _best(lambda: analytic.simulate(p, x0, ta, ua), 1)
    sim_analytic = float(ta[-1])

    def line(label: str, wall: float, sim: float, steps: int | None) -> str:
        per_step = "" if steps is None else f"{wall / steps * 1e6:8.2f} us/step"
        return f"  {label:<44} {sim / wall:10.1f}x real time   {per_step}"

    integrator = mujoco.mjtIntegrator(model.opt.integrator).name.removeprefix("mjINT_")
    print(f"machine: {_cpu_name()}, {platform.python_implementation()} {platform.python_version()}, "
          f"mujoco {mujoco.__version__}, one thread; {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.2f} (other work on the machine slows every figure alike)")
    print(f"model: timestep {h_phys * 1e3:g} ms, {integrator}; chirp run of {sim_time:g} s "
          f"({nsteps} physics steps, {n_sub} per 5 ms sample); best of {args.repeat}")
    print(line("twin.simulate (rollout + named read-back)", t_twin, sim_time, nsteps))
    print(line("mujoco.rollout alone", t_rollout, sim_time, nsteps))
    print(line("mujoco.rollout, bindings' profiler clock on", t_profiled, sim_time, nsteps))
    print(line("Python loop of mj_step", t_loop, sim_time, nsteps))
    print(line(f"analytic.simulate (DOP853 rtol 1e-11, {sim_analytic:g} s)", t_analytic, sim_analytic, None))
    if profiler_enabled() is not False:
        print("MuJoCo's profiler could not be switched off here (twin/profiler.py): every figure pays for it")
    rtf = sim_time / t_twin
    verdict = "meets" if rtf >= TARGET_RTF else "MISSES"
    print(f"twin real-time factor {rtf:.0f}x {verdict} the target of {TARGET_RTF:.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
