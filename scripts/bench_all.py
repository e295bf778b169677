"""Run the benchmarks and regenerate docs/benchmarks.md: one row per figure, current values only.

Each bench script exposes ``measure(quick=...) -> list[dict]`` (rows with figure, command, value,
target); this script imports them by path, runs the ones asked for and writes the table with a
header that names the machine (CPU, cores, memory, Python, mujoco, numpy, BLAS and its threads) and
the date. Nothing in the table is typed by hand.

    python scripts/bench_all.py [--only twin,control,identify,diagnose,demo] [--quick] [--out docs/benchmarks.md]

Times: twin and control take about a minute each, identify about one, diagnose a few minutes and
the demo 3-15 minutes on 2 cores. ``--quick`` runs short versions of each (a smoke run: the figures
are then marked as such and are not the benchmark's).
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import os
import platform
import subprocess
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import ModuleType

SCRIPTS = Path(__file__).resolve().parent
ROOT = SCRIPTS.parent
DEFAULT_OUT = ROOT / "docs" / "benchmarks.md"
COLUMNS = ("figure", "command", "value", "target", "machine")
# benchmark name -> (script, function returning its rows)
BENCHMARKS: Mapping[str, tuple[str, str]] = {
    "twin": ("bench_twin.py", "measure"),
    "control": ("bench_control.py", "measure"),
    "identify": ("bench_identify.py", "measure"),
    "diagnose": ("bench_diagnose.py", "measure_diagnose"),
    "demo": ("bench_diagnose.py", "measure_demo"),
}


def load_script(name: str) -> ModuleType:
    """Import ``scripts/<name>`` as a module (scripts/ is not a package)."""
    path = SCRIPTS / name
    spec = importlib.util.spec_from_file_location(f"_bench_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) / 2**20
    except (OSError, ValueError, IndexError):
        pass
    return None


def _blas() -> str:
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return _numpy_blas()
    pools = [p for p in threadpool_info() if p.get("user_api") == "blas"]
    if not pools:
        return "none found"
    return ", ".join(f"{p.get('internal_api')} {p.get('version')} ({p.get('num_threads')} threads)" for p in pools)


def _numpy_blas() -> str:
    """numpy's build-time BLAS (without threadpoolctl the threads in use are not known)."""
    import numpy

    try:
        blas = numpy.show_config(mode="dicts")["Build Dependencies"]["blas"]
    except (TypeError, KeyError):
        return "unknown"
    return f"{blas.get('name', '?')} {blas.get('version', '')} (numpy's build; threadpoolctl not installed)".strip()


def _load() -> str:
    """The machine's load average: other work on the cores inflates every wall time below."""
    try:
        return ", ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def machine() -> dict[str, str]:
    """What the figures depend on: CPU, cores, memory, Python, mujoco, numpy, BLAS and its threads."""
    import mujoco
    import numpy

    mem = _memory_gib()
    return {
        "CPU": _cpu_model(),
        "cores": str(os.cpu_count()),
        "memory": "unknown" if mem is None else f"{mem:.0f} GiB",
        "Python": f"{platform.python_implementation()} {platform.python_version()}",
        "mujoco": mujoco.__version__,
        "numpy": numpy.__version__,
        "BLAS": _blas(),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "unset"),
        "load average at the start (1, 5, 15 min)": _load(),
    }


def machine_label(info: Mapping[str, str]) -> str:
    """A short name of the machine for the table's column."""
    return f"{info.get('CPU', '?')}, {info.get('cores', '?')} cores"


def _cell(value: object) -> str:
    return str(value).replace("|", "\\|").replace("\n", " ")


def render(rows: Sequence[Mapping[str, str]], info: Mapping[str, str], date: str, *, quick: bool) -> str:
    """The markdown of docs/benchmarks.md for ``rows`` measured on machine ``info`` on ``date``."""
    lines = [
        "# Benchmarks",
        "",
        "Generated by `python scripts/bench_all.py` — do not edit by hand; run the script again.",
        "Every value is measured by the command in its row (run from the repository root).",
        "",
        f"Date: {date}" + (" — **smoke run (`--quick`): short versions, not the benchmark's figures**" if quick else ""),
        "",
        "| machine | |",
        "|---|---|",
        *(f"| {_cell(k)} | {_cell(v)} |" for k, v in info.items()),
        "",
        "Times depend on the machine and on what else runs on it; the speed of a shared machine can",
        "drift by 2x within minutes, so compare figures measured side by side, not across runs.",
        "",
        "| " + " | ".join(COLUMNS) + " |",
        "|" + "---|" * len(COLUMNS),
    ]
    label = machine_label(info)
    for row in rows:
        cells = [row.get("figure", ""), f"`{row['command']}`" if row.get("command") else "",
                 row.get("value", ""), row.get("target", ""), row.get("machine", label)]
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"


def run(names: Sequence[str], *, quick: bool,
        load: Callable[[str], ModuleType] = load_script) -> list[dict[str, str]]:
    """Rows of the benchmarks ``names``, in that order."""
    rows: list[dict[str, str]] = []
    for name in names:
        script, function = BENCHMARKS[name]
        print(f"bench_all: {name} ({script}) ...", file=sys.stderr, flush=True)
        rows.extend(getattr(load(script), function)(quick=quick))
    return rows


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown benchmark(s) {', '.join(unknown) or '(none given)'}; choose from {', '.join(BENCHMARKS)}")
    return names


def main(argv: Sequence[str] | None = None) -> int:
    from twin.reproducible import pin_kernels

    pin_kernels()  # before numpy loads: the kernels the rotpend command runs on (twin.reproducible)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", type=_names, default=list(BENCHMARKS),
                        help=f"comma-separated benchmarks (default all: {','.join(BENCHMARKS)})")
    parser.add_argument("--quick", action="store_true", help="short versions of each (a smoke run)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="markdown file to write")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    rows = run(args.only, quick=args.quick)
    text = render(rows, machine(), dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"), quick=args.quick)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"bench_all: wrote {args.out} ({len(rows)} figures)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
