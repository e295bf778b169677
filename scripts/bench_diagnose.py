"""Wall time of ``rotpend diagnose`` (all candidates) on the default virtual-lab dataset, and of ``rotpend demo``.

Usage: python scripts/bench_diagnose.py [--skip-demo] [--seed N] [--quick]

Prints the machine (cores, load), the dataset size, the diagnose time and the search's share of
it, the verdict, and the demo's time and before/after table (the README's quickstart output).
``--quick`` is a smoke run: diagnose screens and refits backlash alone with one refit iteration,
and the demo runs one round.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

WORKERS = 2


def raw_rate() -> float:
    """Raw mujoco.rollout steps/s on two threads (scripts/bench_identify.py ``raw_throughput``)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_bench_identify", Path(__file__).with_name("bench_identify.py"))
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return float(module.raw_throughput())


def run_diagnose(*, seed: int = 0, quick: bool = False) -> dict[str, object]:
    """Diagnose the true plant of the demo's data with both hidden effects set to zero, the priors
    centred on the shipped model as the demo's (``--priors`` the shipped MJCF), on WORKERS workers."""
    from identification import demo
    from identification.dataset import load_dataset
    from identification.diagnose import diagnose
    from identification.diagnosis.executor import executor_for
    from identification.lab import make_lab_dataset, truth_paths
    from twin.effects import add_effect, effects_present
    from twin.model import load_spec

    with tempfile.TemporaryDirectory() as tmp:
        data = make_lab_dataset(Path(tmp) / "data", effects=demo.HIDDEN, seed=seed)
        experiments = list(load_dataset(data).experiments)
        _, truth_xml = truth_paths(data)
        model = load_spec(truth_xml)
        for name, joint, _ in effects_present(model):
            add_effect(model, name, 0.0, joint=joint)
        options = {"effects": ["backlash"], "max_nfev": 1} if quick else {}
        t0 = time.perf_counter()
        with executor_for(workers=WORKERS) as ex:
            d = diagnose(model, experiments, progress=False, reference=load_spec(), executor=ex, **options)
        wall = time.perf_counter() - t0
    return {"diagnosis": d, "wall": wall, "runs": len(experiments),
            "samples": sum(len(e.t) for e in experiments)}


def run_demo(*, seed: int = 0, quick: bool = False) -> dict[str, object]:
    """``rotpend demo`` into a temporary folder; ``quick``: one round, two refit iterations a stage."""
    from identification import demo

    options = {"rounds": 1, "max_nfev": 2} if quick else {}
    before = raw_rate()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        r = demo.run_demo(Path(tmp) / "demo", seed=seed, **options)
        wall = time.perf_counter() - t0
        summary = demo.format_summary(r)
    return {"result": r, "wall": wall, "summary": summary, "raw": 0.5 * (before + raw_rate())}


def measure_diagnose(*, quick: bool = False) -> list[dict[str, str]]:
    """The diagnose figure as a table row."""
    r = run_diagnose(quick=quick)
    found = r["diagnosis"].search
    return [{"figure": f"diagnose on the demo's data from the true plant without its effects ({r['runs']} runs, "
                       f"{len(found.screens)} candidates screened, {len(found.refits)} refitted, {WORKERS} workers)",
             "command": "python scripts/bench_diagnose.py --skip-demo" + (" --quick" if quick else ""),
             "value": f"{r['wall']:.1f} s wall", "target": "<= 45 s" if not quick else ""},
            {"figure": "diagnose: its search by phase (wall seconds; identification.diagnosis.search.Search.phases)",
             "command": "python scripts/bench_diagnose.py --skip-demo" + (" --quick" if quick else ""),
             "value": by_phase(found.phases), "target": ""}]


def by_phase(phases: dict[str, float]) -> str:
    """Phase seconds as one line: "name 12 s, ..."."""
    return ", ".join(f"{name} {s:.0f} s" for name, s in phases.items())


def measure_demo(*, quick: bool = False) -> list[dict[str, str]]:
    """The demo's end-to-end time and its final test NRMSE as table rows."""
    r = run_demo(quick=quick)
    print(r["summary"], file=sys.stderr)  # the README's quickstart output, from this run
    res = r["result"]
    steps = [s for s in res.steps if s.model is not None]
    command = "python scripts/bench_diagnose.py" + (" --quick" if quick else "")
    split = ", ".join(f"{k} {v:.0f} s" for k, v in res.seconds.items())
    rows = [{"figure": "rotpend demo, end to end" + (" (one round)" if quick else ""), "command": command,
             "value": f"{r['wall']:.0f} s wall ({split})", "target": "<= 120 s" if not quick else ""}]
    rows.append({"figure": "rotpend demo, its wall time in raw mujoco.rollout steps (wall x the raw rate on 2 threads, "
                           "the mean of just before and just after): comparable across the machine's speed drift",
                 "command": command, "value": f"{r['wall'] * r['raw'] / 1e6:.0f} M steps ({r['raw'] / 1e3:.0f}k steps/s)",
                 "target": ""})
    rows.append({"figure": "demo: the improve step by phase, summed over its rounds (wall seconds; "
                           "identification.diagnosis.improve.Improvement.phases)",
                 "command": command, "value": by_phase(res.phases), "target": ""})
    if steps:
        rows.append({"figure": "demo: mean test NRMSE, identified model -> final model", "command": command,
                     "value": f"{steps[0].before:.4f} -> {steps[-1].after:.4f}", "target": ""})
    return rows


def main() -> int:
    from twin.reproducible import pin_kernels

    pin_kernels()  # before numpy loads: the kernels the rotpend command runs on (twin.reproducible)
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--skip-demo", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="a smoke run (see above)")
    args = parser.parse_args()
    print(f"cores {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}")
    r = run_diagnose(seed=args.seed, quick=args.quick)
    print(f"dataset: {r['runs']} runs, {r['samples']} samples ({r['samples'] * 0.005:.0f} s of data)")
    found = r["diagnosis"].search
    print(f"diagnose ({len(found.screens)} candidates screened, {len(found.refits)} refitted, {WORKERS} workers): "
          f"{r['wall']:.1f} s wall, of which the search {found.seconds:.1f} s ({by_phase(found.phases)})")
    print(f"  verdict: {r['diagnosis'].verdict}")
    if args.skip_demo:
        return 0
    d = run_demo(seed=args.seed, quick=args.quick)
    res = d["result"]
    print(f"demo: {d['wall']:.1f} s wall (" + ", ".join(f"{k} {v:.0f} s" for k, v in res.seconds.items()) + ")"
          + f"; x raw rollout {d['raw'] / 1e3:.0f}k steps/s = {d['wall'] * d['raw'] / 1e6:.0f} M steps")
    print(f"  improve by phase: {by_phase(res.phases)}")
    print(d["summary"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
