"""Progress on stderr: a bar on a terminal, plain short lines in a log, nothing with --quiet."""

from __future__ import annotations

import io
import math
import os
import pty
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from identification.dataset import write_dataset
from identification.experiments import Experiment, compile_for, predict
from twin.cli import main
from twin.model import load_spec
from twin.progress import Progress, Stopwatch, say, summed

H = 0.005
COUNT = 2 * math.pi / 4096  # rad per encoder count
ESCAPES = re.compile(r"\x1b\[|\r")  # what a redrawn bar writes (cursor moves, carriage returns)


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _swings(folder: Path, n: int = 3, seconds: float = 2.0) -> Path:
    """Free swings of link 2 on the shipped model, read by a 4096-count encoder."""
    spec = load_spec()
    t = np.arange(0.0, seconds, H)
    runs = []
    for k in range(n):
        e = Experiment(name=f"swing_{k}", kind="free_swing", t=t, u=np.zeros((len(t), 1)),
                       y=np.column_stack([np.full(len(t), -math.pi), np.full(len(t), 0.5 + 0.4 * k)]),
                       fixed={"theta1": -math.pi}, split="test" if k == n - 1 else "train")  # fmt: skip
        (y,) = predict(compile_for(spec, e), [e])
        y[:, 1] = np.round(y[:, 1] / COUNT) * COUNT
        runs.append(Experiment(name=e.name, kind=e.kind, t=t, u=e.u, y=y, fixed=e.fixed, split=e.split))
    write_dataset(folder, runs)
    return folder


def _identify(tmp_path: Path, *extra: str) -> list[str]:
    data = _swings(tmp_path / "data")
    return ["identify", str(data), "--out", str(tmp_path / "fit.xml"), "--no-polish", "--max-iterations", "2", *extra]


def test_a_log_gets_plain_lines_and_a_status_line_no_escape_codes():
    log = io.StringIO()
    with Progress("task", total=3, stream=log, every=0.0) as bar:
        bar.note("a note")
        bar.update(status="cost 1")
        bar.update(2, status="cost 0.5")
    say("after", stream=log)
    assert bar.mode == "lines"
    assert log.getvalue().splitlines() == ["a note", "task: 1/3  cost 1", "task: 3/3  cost 0.5", "after"]
    assert not ESCAPES.search(log.getvalue())


def test_status_lines_in_a_log_are_throttled():
    log = io.StringIO()
    with Progress("task", total=100, stream=log) as bar:
        for _ in range(100):
            bar.update()
    assert log.getvalue() == ""  # 100 quick steps: no status line before STATUS_EVERY s


def test_quiet_prints_nothing_even_on_a_terminal():
    term = FakeTerminal()
    with Progress("task", total=2, stream=term, quiet=True, every=0.0) as bar:
        bar.note("a note")
        bar.update()
    say("x", quiet=True, stream=term)
    assert bar.mode == "off" and bar.count == 1
    assert term.getvalue() == ""


def test_a_terminal_gets_a_bar_and_notes_above_it():
    term = FakeTerminal()
    with Progress("fitting", total=4, stream=term) as bar:
        bar.update(status="cost 2.5e-03")
        bar.note("stage done")
    out = term.getvalue()
    assert bar.mode == "bar"
    assert "\r" in out and "fitting" in out and "1/4" in out and "cost 2.5e-03" in out
    assert "stage done\n" in out


def test_identify_in_a_log_shows_its_stages_without_escape_codes(tmp_path, capsys):
    assert main(_identify(tmp_path)) == 0
    err = capsys.readouterr().err
    assert "identify: stage 1 link 2: free swings" in err and "identify: wrote" in err
    assert not ESCAPES.search(err)


def test_identify_quiet_prints_only_its_result_on_stderr(tmp_path, capsys):
    assert main(_identify(tmp_path, "--quiet")) == 0
    captured = capsys.readouterr()
    assert captured.err.splitlines() == [f"identify: wrote {tmp_path / 'fit.xml'}"]
    assert "Identified combinations:" in captured.out


def test_identify_on_a_terminal_draws_a_bar(tmp_path):
    argv = _identify(tmp_path)
    controller, terminal = pty.openpty()
    try:
        proc = subprocess.run([sys.executable, "-m", "twin.cli", *argv], stdin=subprocess.DEVNULL,
                              stdout=subprocess.PIPE, stderr=terminal, timeout=120,
                              cwd=Path(__file__).parents[1])  # fmt: skip
        os.close(terminal)
        chunks = []
        while True:
            try:
                chunk = os.read(controller, 65536)
            except OSError:  # the terminal side is closed: all read
                break
            if not chunk:
                break
            chunks.append(chunk)
    finally:
        os.close(controller)
    err = b"".join(chunks).decode(errors="replace")
    assert proc.returncode == 0, err
    assert re.search(r"identify stage 1: +\d+%\|", err), err  # tqdm's bar: desc, percentage, bar
    assert "\r" in err and "identify: wrote" in err


@pytest.mark.parametrize("terminal", [False, True])
def test_diagnose_refits_show_a_bar_on_a_terminal_and_lines_otherwise(tmp_path, monkeypatch, terminal):
    """The search's score test and refits: a tqdm bar for each on a terminal, plain lines in a log;
    either way one result line per refitted candidate and one for the null's own structure refitted
    as they are (the test's null)."""
    from identification.dataset import load_dataset
    from identification.diagnosis.candidate import Candidate
    from identification.diagnosis.search import search, to_refit

    stream = FakeTerminal() if terminal else io.StringIO()
    monkeypatch.setattr(sys, "stderr", stream)
    exps = list(load_dataset(_swings(tmp_path / "data", n=4)).experiments)
    spec = load_spec()
    cands = [Candidate.on(spec, "dry_friction", "theta2"), Candidate.on(spec, "quadratic_drag", "theta2")]
    found = search(spec, exps, candidates=cands, max_nfev=1)
    assert len(found.screens) == 2 and len(found.refits) == len(to_refit(found.screens)) >= 1
    err = stream.getvalue()
    assert "2 candidates" in err and "refitting the model's own structure" in err
    refit_lines = [ln for ln in err.splitlines() if ln.lstrip().startswith("refit ")]
    assert len(refit_lines) == len(found.refits) + 1
    assert refit_lines[0].split()[1:3] == ["parameters", "only"]
    assert {ln.split()[1] for ln in refit_lines[1:]} == {r.label for r in found.refits}
    assert all("LR" in ln and "train MSE/noise" in ln for ln in refit_lines), refit_lines
    assert [ln for ln in err.splitlines() if ln.lstrip().startswith("test MSE/noise: null ")]  # the test's null
    if terminal:
        assert re.search(r"score test: +\d+%\|", err) and re.search(r"refits: +\d+%\|", err), err
    else:
        assert not ESCAPES.search(err)
        assert "%|" not in err


def test_a_stopwatch_sums_a_phase_run_twice_and_keeps_one_that_raised():
    clock = Stopwatch()
    with clock.phase("a"):
        pass
    with pytest.raises(KeyboardInterrupt), clock.phase("b"):
        raise KeyboardInterrupt
    first = clock.phases["a"]
    with clock.phase("a"):
        pass
    assert list(clock.phases) == ["a", "b"]
    assert clock.phases["a"] >= first >= 0.0 and clock.phases["b"] >= 0.0
    assert summed([{"x": 1.0, "y": 2.0}, {"y": 3.0, "z": 4.0}]) == {"x": 1.0, "y": 5.0, "z": 4.0}
