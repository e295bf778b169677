"""Wall and CPU time of the full staged identification and the physics throughput during it.

Dataset: the default virtual lab (identification.lab.make_lab_dataset, seed 0, no hidden effect).
Prints the machine's load (other work on the 2 cores inflates wall time: CPU time is printed
too), the time per stage, the simulated steps per second during the fit, the time spent inside
mujoco.rollout, and the raw mujoco.rollout throughput of the same model on the same machine
(measured before and after), so the share of time spent in physics is
(steps/s during fit) / (raw steps/s). Target: <= 60 s on this 2-core machine.

    python scripts/bench_identify.py [--no-polish] [--start model|table4|table9] [--quick]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from twin.reproducible import pin_kernels

pin_kernels()  # before numpy loads: the kernels the rotpend command runs on (twin.reproducible)

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import rollout  # noqa: E402

from identification.dataset import load_dataset  # noqa: E402
from identification.lab import make_lab_dataset  # noqa: E402
from identification.staged import STARTS, identify, start_parameters  # noqa: E402
from twin.model import load_spec  # noqa: E402


def raw_throughput(nthread: int = 2, nbatch: int = 20, nstep: int = 4000) -> float:
    """Steps per second of mujoco.rollout on the twin (random commands, nthread threads)."""
    model = load_spec().compile()
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    state = np.zeros(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    ctrl = np.random.default_rng(0).uniform(-0.3, 0.3, (nbatch, nstep, model.nu))
    t = time.perf_counter()
    rollout.rollout([model] * nbatch, datas, np.tile(state, (nbatch, 1)), ctrl)
    return nbatch * nstep / (time.perf_counter() - t)


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} cores"


def run(*, polish: bool = True, start: str = "model", max_nfev: int | None = None) -> dict[str, object]:
    """Identify the default virtual lab (seed 0); wall, CPU, steps and raw throughput around it."""
    folder = Path(tempfile.mkdtemp(prefix="bench_identify_"))
    make_lab_dataset(folder / "lab", seed=0)
    exps = list(load_dataset(folder / "lab").experiments)
    load_before = _load()
    raw_before = raw_throughput()
    spec = load_spec()
    budget = {} if max_nfev is None else {"max_nfev": max_nfev}
    cpu0, t = os.times(), time.perf_counter()
    result = identify(spec, exps, start=start_parameters(start, spec), polish=polish, quiet=True, **budget)
    wall, cpu1 = time.perf_counter() - t, os.times()
    return {"experiments": exps, "seconds": sum(len(e.t) * e.h for e in exps), "result": result,
            "wall": wall, "cpu": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system),
            "raw_before": raw_before, "raw_after": raw_throughput(), "load_before": load_before,
            "load_after": _load()}


def measure(*, quick: bool = False) -> list[dict[str, str]]:
    """This benchmark's figures as table rows; ``quick``: 2 evaluations a stage, no polish."""
    r = run(polish=not quick, max_nfev=2 if quick else None)
    result = r["result"]
    command = "python scripts/bench_identify.py" + (" --quick" if quick else "")
    raw = 0.5 * (r["raw_before"] + r["raw_after"])
    rate = result.steps / r["wall"]
    data = f"default virtual lab ({len(r['experiments'])} runs, {r['seconds']:.0f} s of data)"
    return [
        {"figure": f"staged identification, {data}", "command": command,
         "value": f"{r['wall']:.1f} s wall, {r['cpu']:.1f} s CPU", "target": "<= 60 s" if not quick else ""},
        {"figure": "simulated steps of that identification", "command": command,
         "value": f"{result.steps / 1e6:.2f} M, {rate:.0f} steps/s, physics share ~{100 * rate / raw:.0f}% of "
                  f"raw mujoco.rollout ({raw:.0f} steps/s on 2 threads)", "target": ""},
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-polish", action="store_true")
    parser.add_argument("--start", default="model", choices=STARTS)
    parser.add_argument("--quick", action="store_true", help="2 evaluations a stage, no polish (a smoke run)")
    args = parser.parse_args()
    r = run(polish=not (args.no_polish or args.quick), start=args.start, max_nfev=2 if args.quick else None)
    result = r["result"]
    print(f"dataset: default virtual lab (seed 0), {len(r['experiments'])} runs, {r['seconds']:.0f} s of data")
    print(f"before: {r['load_before']}")
    raw_before, raw_after, wall, cpu = r["raw_before"], r["raw_after"], r["wall"], r["cpu"]
    raw = 0.5 * (raw_before + raw_after)
    for s in result.stages:
        f = s.fit
        print(f"  {s.title}: {s.seconds:.1f} s, {f.njev} iterations, {f.nfev} evaluations, {f.steps} steps, "
              f"{f.physics_seconds:.1f} s in rollout")  # fmt: skip
    other = result.seconds - sum(s.seconds for s in result.stages)
    print(f"  initializer, mirror check bookkeeping and fit tables: {other:.1f} s")
    print(f"after: {r['load_after']}")
    print(f"wall time of staged identification: {wall:.1f} s (target <= 60 s); CPU time (user+sys) {cpu:.1f} s")
    rate = result.steps / wall
    print(f"simulated steps: {result.steps}, {rate:.0f} steps/s during the fit; "
          f"{result.physics_seconds:.1f} s of the wall time inside mujoco.rollout "
          f"({100 * result.physics_seconds / wall:.0f} %)")  # fmt: skip
    print(f"raw mujoco.rollout: {raw:.0f} steps/s (2 threads; {raw_before:.0f} before, {raw_after:.0f} after)"
          f"  -> physics share ~{100 * rate / raw:.0f} %")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
