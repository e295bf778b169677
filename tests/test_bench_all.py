"""scripts/bench_all.py's table writer on fake figures: the markdown, not the timings."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_all.py"


@pytest.fixture(scope="module")
def bench_all():
    spec = importlib.util.spec_from_file_location("_bench_all_under_test", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


INFO = {"CPU": "Test CPU 9000", "cores": "2", "memory": "24 GiB", "Python": "CPython 3.11.7",
        "mujoco": "4.0.1", "numpy": "2.0.0", "BLAS": "openblas 0.3 (2 threads)", "OPENBLAS_NUM_THREADS": "unset"}
ROWS = [
    {"figure": "twin speed", "command": "python scripts/bench_twin.py", "value": "440x real time", "target": ">= 150x"},
    {"figure": "LQR, peak |u|", "command": "python scripts/bench_control.py", "value": "|theta| < 0.01 at 3.6 s",
     "target": ""},
]


def _table(text: str) -> list[list[str]]:
    """Rows of the figure table (the one whose header starts with '| figure')."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| figure |"))
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        rows.append(line)
    return rows


def test_one_row_per_figure_with_the_five_columns(bench_all):
    text = bench_all.render(ROWS, INFO, "2025-01-02 03:04 UTC", quick=False)
    table = _table(text)
    assert table[0] == "| figure | command | value | target | machine |"
    assert table[1] == "|---|---|---|---|---|"
    body = table[2:]
    assert len(body) == len(ROWS)
    assert body[0] == ("| twin speed | `python scripts/bench_twin.py` | 440x real time | >= 150x | "
                       "Test CPU 9000, 2 cores |")
    # a '|' inside a cell is escaped, so the row keeps five cells
    for line in body:
        assert len(re.split(r"(?<!\\)\|", line)) == 5 + 2  # five cells between the outer bars
    assert "peak \\|u\\|" in body[1] and "\\|theta\\|" in body[1]


def test_header_names_the_machine_and_the_date(bench_all):
    text = bench_all.render(ROWS, INFO, "2025-01-02 03:04 UTC", quick=False)
    assert text.startswith("# Benchmarks\n")
    assert "Date: 2025-01-02 03:04 UTC\n" in text
    for key, value in INFO.items():
        assert f"| {key} | {value} |" in text
    assert "smoke run" not in text
    assert "smoke run" in bench_all.render(ROWS, INFO, "2025-01-02", quick=True)


def test_run_collects_each_benchmarks_rows_in_order(bench_all):
    class Fake:
        def __init__(self, tag):
            self.tag = tag

        def measure(self, *, quick):
            return [{"figure": f"{self.tag} {quick}", "command": "c", "value": "v", "target": ""}]

        measure_diagnose = measure_demo = measure

    rows = bench_all.run(["control", "twin"], quick=True, load=Fake)
    assert [r["figure"] for r in rows] == ["bench_control.py True", "bench_twin.py True"]


def test_only_refuses_an_unknown_benchmark(bench_all, capsys):
    with pytest.raises(SystemExit) as exc:
        bench_all.main(["--only", "twin,nope"])
    assert exc.value.code == 2
    assert "nope" in capsys.readouterr().err
