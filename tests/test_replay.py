"""Replay of twin logs: exact reproduction, divergence detection, bad input via the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from twin.controllers import make_controller
from twin.logging import LoopLogger
from twin.loop import InputStep, TorqueImpulse, run_loop
from twin.model import DEFAULT_MODEL, Twin
from twin.replay import nrmse, replay_log


@pytest.fixture(scope="module")
def lqr_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "lqr.mcap"
    run_loop(Twin.from_file(), make_controller("lqr"), x0=np.array([0, 0, 0.1, 0, 0.0]), duration=3.0,
             logger=LoopLogger(path), sensor="realistic", seed=4,
             disturbances=(TorqueImpulse(1.0, 2e-4), InputStep(2.0, 0.05)))
    return path


@pytest.mark.parametrize("mode", ["open", "closed"])
def test_replay_reproduces_to_1e9(lqr_log: Path, mode: str) -> None:
    result = replay_log(lqr_log, mode=mode)
    figures = result.figures()
    assert figures["theta1"]["max_error"] <= 1e-9
    assert figures["theta2"]["max_error"] <= 1e-9
    assert figures["u"]["max_error"] <= 1e-9
    assert result.diverged_at is None


def test_open_loop_replay_on_other_model_diverges(lqr_log: Path, tmp_path: Path) -> None:
    other = tmp_path / "other.xml"
    other.write_text(DEFAULT_MODEL.read_text().replace('damping="5.33518"', 'damping="5.0"'))
    opened = replay_log(lqr_log, model=other, mode="open")
    assert opened.diverged_at is not None  # unstable up-up: a 6% damping change is enough
    closed = replay_log(lqr_log, model=other, mode="closed")
    assert closed.figures()["theta1"]["max_error"] < 0.05  # the controller keeps it up


def test_nrmse() -> None:
    y = np.sin(np.linspace(0, 6, 100))
    assert nrmse(y, y) == 0
    assert nrmse(y, np.full(100, y.mean())) == pytest.approx(1.0)


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "twin.cli", *args], capture_output=True, text=True)


def test_cli_bad_input_one_line(tmp_path: Path, lqr_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """In-process through the CLI entry point (the error handling is in main; no interpreter start-up)."""
    from twin.cli import main

    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"junk")
    for args in (("replay", str(junk)), ("replay", str(tmp_path / "none.mcap")), ("control", "nosuch")):
        assert main(list(args)) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(lqr_log.read_bytes()[: lqr_log.stat().st_size * 2 // 3])
    assert main(["replay", str(cut), "--json"]) == 0
    out = capsys.readouterr()
    assert "warning" in out.err and '"theta1"' in out.out


def test_cli_control_and_replay_plot(tmp_path: Path) -> None:
    """The real commands in their own processes: a logged control run, then its closed-loop replay."""
    log = tmp_path / "run.mcap"
    proc = _cli("control", "lqr", "--duration", "1", "--log", str(log), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["ticks"] == 201
    plot = tmp_path / "r.png"
    proc = _cli("replay", str(log), "--mode", "closed", "--plot", str(plot), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["figures"]["theta1"]["max_error"] <= 1e-9
    assert plot.stat().st_size > 1000
