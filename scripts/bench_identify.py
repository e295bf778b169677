"""Wall time of the full staged identification and physics throughput during it.

Dataset: the default virtual lab (identification.lab.make_lab_dataset, no hidden effect) when that
module exists, else the synthetic seed-like runs of tests/test_identify.py. Prints the wall time
(target <= 60 s on 2 cores), the simulated steps per second during the fit and the raw
mujoco.rollout throughput of the same model on the same machine, so the share of time spent in
physics is (steps/s during fit) / (raw steps/s).

    python scripts/bench_identify.py [--no-polish]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout

from identification.staged import identify
from twin.model import load_spec


def _experiments() -> tuple[list, str]:
    try:
        from identification.dataset import load_dataset
        from identification.lab import make_lab_dataset
    except ImportError:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
        from test_identify import synthetic_experiments, truth_spec

        exps, _ = synthetic_experiments(truth_spec()[0])
        return exps, "synthetic (tests/test_identify.py)"
    folder = Path(tempfile.mkdtemp(prefix="bench_identify_"))
    make_lab_dataset(folder / "lab", seed=0)
    return list(load_dataset(folder / "lab").experiments), "default virtual lab"


def raw_throughput(nthread: int = 2, nbatch: int = 20, nstep: int = 4000) -> float:
    """Steps per second of mujoco.rollout on the twin (random commands, nthread threads)."""
    model = load_spec().compile()
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    state = np.zeros(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    ctrl = np.random.default_rng(0).uniform(-0.3, 0.3, (nbatch, nstep, model.nu))
    t = time.perf_counter()
    rollout.rollout([model] * nbatch, datas, np.tile(state, (nbatch, 1)), ctrl)
    return nbatch * nstep / (time.perf_counter() - t)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-polish", action="store_true")
    args = parser.parse_args()
    exps, what = _experiments()
    seconds = sum(len(e.t) * e.h for e in exps)
    print(f"dataset: {what}, {len(exps)} runs, {seconds:.0f} s of data")
    raw_before = raw_throughput()
    t = time.perf_counter()
    result = identify(load_spec(), exps, polish=not args.no_polish, quiet=True)
    wall = time.perf_counter() - t
    raw_after = raw_throughput()
    raw = 0.5 * (raw_before + raw_after)
    rate = result.steps / wall
    for s in result.stages:
        print(f"  {s.title}: {s.seconds:.1f} s, {s.fit.njev} iterations, {s.fit.steps} steps")
    print(f"wall time of staged identification: {wall:.1f} s (target <= 60 s)")
    print(f"simulated steps: {result.steps}, {rate:.0f} steps/s during the fit")
    print(f"raw mujoco.rollout: {raw:.0f} steps/s (2 threads)  -> physics share ~{100 * rate / raw:.0f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
