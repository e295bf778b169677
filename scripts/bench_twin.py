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


def timings(model_path: Path | None = None, *, duration: float = 20.0, repeat: int = 5,
            analytic_duration: float = 2.0) -> dict[str, float | int | str]:
    """Wall seconds of each variant on one chirp run, with the run's size (see the module doc)."""
    spec = load_spec(model_path)
    twin = Twin.from_spec(spec, source=model_path or "model/rotpend.xml")
    model = twin.model
    n_sub = substeps(twin)
    t = time_grid(duration)
    u = chirp(t, amplitude=0.3)
    x0 = np.array([0.0, 0.0, -math.pi + 0.5, 0.3, 0.0])

    data = mujoco.MjData(model)
    simulate(twin, x0, u, data=data)  # warm-up
    t_twin = _best(lambda: simulate(twin, x0, u, data=data), repeat)

    twin.set_state(data, x0, u=float(u[0]))
    initial = twin.initial_state_vector(data)[None]
    control = np.repeat(u[:-1], n_sub).reshape(1, -1, 1)
    rollout.rollout(model, data, initial, control)
    t_rollout = t_profiled = math.inf
    for _ in range(repeat):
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

    t_loop = _best(step_loop, repeat)

    p = read_identifiable(spec)
    ta = time_grid(analytic_duration)
    ua = chirp(ta, amplitude=0.3)
    t_analytic = _best(lambda: analytic.simulate(p, x0, ta, ua), 1)
    return {
        "sim": float(t[-1]), "steps": (len(u) - 1) * n_sub, "substeps": n_sub, "repeat": repeat,
        "timestep": model.opt.timestep,
        "integrator": mujoco.mjtIntegrator(model.opt.integrator).name.removeprefix("mjINT_"),
        "twin": t_twin, "rollout": t_rollout, "profiled": t_profiled, "loop": t_loop,
        "analytic": t_analytic, "analytic_sim": float(ta[-1]),
    }


def measure(model_path: Path | None = None, *, quick: bool = False) -> list[dict[str, str]]:
    """The figures of this benchmark as table rows (figure, command, value, target); ``quick``: 2 s, one run."""
    duration, repeat = (2.0, 1) if quick else (20.0, 5)
    r = timings(model_path, duration=duration, repeat=repeat)
    command = "python scripts/bench_twin.py" + (" --duration 2 --repeat 1" if quick else "")
    sim, steps = r["sim"], r["steps"]

    def row(figure: str, wall: float, target: str = "") -> dict[str, str]:
        value = f"{sim / wall:.0f}x real time ({wall / steps * 1e6:.2f} us/step)"
        return {"figure": figure, "command": command, "value": value, "target": target}

    return [
        row(f"twin.simulate, one core, {r['integrator']} {r['timestep'] * 1e3:g} ms, {sim:g} s chirp",
            r["twin"], f">= {TARGET_RTF:.0f}x"),
        row("mujoco.rollout alone, MuJoCo's profiler off", r["rollout"]),
        row("mujoco.rollout alone, the bindings' profiler clock on", r["profiled"]),
        row("Python loop of mj_step", r["loop"]),
        {"figure": f"analytic model, DOP853 rtol 1e-11, {r['analytic_sim']:g} s", "command": command,
         "value": f"{r['analytic_sim'] / r['analytic']:.1f}x real time", "target": "(reference)"},
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--analytic-duration", type=float, default=2.0,
                        help="simulated seconds for the (slow) analytic reference")
    args = parser.parse_args(argv)
    r = timings(args.model, duration=args.duration, repeat=args.repeat,
                analytic_duration=args.analytic_duration)
    sim_time, nsteps = r["sim"], r["steps"]

    def line(label: str, wall: float, sim: float, steps: int | None) -> str:
        per_step = "" if steps is None else f"{wall / steps * 1e6:8.2f} us/step"
        return f"  {label:<44} {sim / wall:10.1f}x real time   {per_step}"

    print(f"machine: {_cpu_name()}, {platform.python_implementation()} {platform.python_version()}, "
          f"mujoco {mujoco.__version__}, one thread; {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.2f} (other work on the machine slows every figure alike)")
    print(f"model: timestep {r['timestep'] * 1e3:g} ms, {r['integrator']}; chirp run of {sim_time:g} s "
          f"({nsteps} physics steps, {r['substeps']} per 5 ms sample); best of {args.repeat}")
    print(line("twin.simulate (rollout + named read-back)", r["twin"], sim_time, nsteps))
    print(line("mujoco.rollout alone", r["rollout"], sim_time, nsteps))
    print(line("mujoco.rollout, bindings' profiler clock on", r["profiled"], sim_time, nsteps))
    print(line("Python loop of mj_step", r["loop"], sim_time, nsteps))
    print(line(f"analytic.simulate (DOP853 rtol 1e-11, {r['analytic_sim']:g} s)", r["analytic"],
               r["analytic_sim"], None))
    if profiler_enabled() is not False:
        print("MuJoCo's profiler could not be switched off here (twin/profiler.py): every figure pays for it")
    rtf = sim_time / r["twin"]
    verdict = "meets" if rtf >= TARGET_RTF else "MISSES"
    print(f"twin real-time factor {rtf:.0f}x {verdict} the target of {TARGET_RTF:.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
