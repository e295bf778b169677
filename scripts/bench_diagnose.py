"""Wall time of ``rotpend diagnose`` (all candidates) on the default virtual-lab dataset, and of ``rotpend demo``.

Usage: python scripts/bench_diagnose.py [--skip-demo] [--seed N]

Prints the machine (cores, load), the dataset size, the diagnose time split into its stages, the
verdict, and the demo's time and before/after table (the README's headline).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--skip-demo", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    from identification import demo
    from identification.dataset import load_dataset
    from identification.diagnose import diagnose
    from identification.lab import make_lab_dataset, truth_paths
    from twin.effects import add_effect, effects_present
    from twin.model import load_spec

    print(f"cores {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        data = make_lab_dataset(Path(tmp) / "data", effects=demo.HIDDEN, seed=args.seed)
        experiments = list(load_dataset(data).experiments)
        _, truth_xml = truth_paths(data)
        model = load_spec(truth_xml)
        for name, joint, _ in effects_present(model):
            add_effect(model, name, 0.0, joint=joint)
        samples = sum(len(e.t) for e in experiments)
        print(f"dataset: {len(experiments)} runs, {samples} samples ({samples * 0.005:.0f} s of data)")
        t0 = time.perf_counter()
        d = diagnose(model, experiments, progress=False, start=load_spec())  # as the CLI: --start twin
        wall = time.perf_counter() - t0
        rk = d.ranking
        print(
            f"diagnose (all {len(rk.screens)} candidates screened, {len(rk.results)} refitted, 2 workers): "
            f"{wall:.1f} s wall, of which candidates {rk.seconds:.1f} s"
        )
        print(f"  verdict: {d.verdict}")
    if args.skip_demo:
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        r = demo.run_demo(Path(tmp) / "demo", seed=args.seed)
        wall = time.perf_counter() - t0
        print(f"demo: {wall:.1f} s wall (" + ", ".join(f"{k} {v:.0f} s" for k, v in r.seconds.items()) + ")")
        print(demo.format_summary(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
