"""`rotpend simulate` and `rotpend crosscheck`: outputs and exit codes (0 ok, 1 check failed, 2 bad input)."""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import subprocess
import sys

import pytest

from twin import cli
from twin import crosscheck as cc


def _csv_rows(path):
    with path.open(newline="") as fh:
        return list(csv.reader(fh))


def test_help_lists_the_commands():
    out = subprocess.run([sys.executable, "-m", "twin.cli", "--help"], capture_output=True, text=True, check=False)
    assert out.returncode == 0
    assert "simulate" in out.stdout and "crosscheck" in out.stdout and "improve" in out.stdout


def test_help_imports_no_command():
    """`rotpend --help` loads none of the commands (it took ~1.2 s of imports before, 4 s on a busy
    machine); `rotpend diagnose --help` loads diagnose and what it needs, not the other commands."""
    code = (
        "import sys, contextlib, io\n"
        "from twin import cli\n"
        "for argv in (['--help'], ['diagnose', '--help']):\n"
        "    with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
        "        cli.main(argv)\n"
        "    print(argv[0], 'mujoco' in sys.modules, 'twin.crosscheck' in sys.modules, 'identification.diagnose' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.splitlines() == ["--help False False False", "diagnose True False True"]


@pytest.mark.parametrize("signal", ["step", "chirp", "sine"])
def test_simulate_writes_the_dataset_columns(tmp_path, capsys, signal):
    out = tmp_path / "run.csv"
    code = cli.main(["simulate", "--input", signal, "--duration", "1", "--out", str(out)])
    assert code == 0
    rows = _csv_rows(out)
    assert rows[0] == ["t", "u", "theta1", "theta2"]
    assert len(rows) == 1 + 201
    assert float(rows[1][0]) == 0.0 and float(rows[2][0]) == pytest.approx(0.005)
    assert "wrote 201 samples" in capsys.readouterr().out


def test_simulate_from_a_csv_input(tmp_path):
    source = tmp_path / "u.csv"
    source.write_text("t,u\n" + "".join(f"{k * 0.005:.3f},{0.1 if k > 10 else 0.0}\n" for k in range(50)))
    out = tmp_path / "run.csv"
    assert cli.main(["simulate", "--input", str(source), "--initial", "-3.0", "0.2", "--out", str(out)]) == 0
    rows = _csv_rows(out)
    assert len(rows) == 51
    assert float(rows[1][2]) == pytest.approx(-3.0) and float(rows[1][3]) == pytest.approx(0.2)


def test_simulate_writes_the_clipped_u_and_warns_once(tmp_path, capsys):
    """|u| > 1 is clipped by the motor's ctrlrange: the CSV holds the u the motor got (so a later
    identification sees the real input) and one stderr line says how many samples and the max |u|."""
    source = tmp_path / "u.csv"
    values = [0.0] * 10 + [1.5, -1.25, 2.0] + [0.5] * 37
    source.write_text("t,u\n" + "".join(f"{k * 0.005:.3f},{v}\n" for k, v in enumerate(values)))
    out = tmp_path / "run.csv"
    assert cli.main(["simulate", "--input", str(source), "--out", str(out)]) == 0
    rows = _csv_rows(out)
    assert len(rows) == 51
    assert [float(r[1]) for r in rows[1:]] == [max(-1.0, min(1.0, v)) for v in values]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "warning: 3 of 50 input samples are outside the motor's range [-1, 1]" in err[0]
    assert "max |u| = 2" in err[0]
    # the same trajectory as the clipped input gives: MuJoCo applied the clipped u all along
    clipped = tmp_path / "clipped.csv"
    clipped.write_text("t,u\n" + "".join(f"{k * 0.005:.3f},{max(-1.0, min(1.0, v))}\n" for k, v in enumerate(values)))
    again = tmp_path / "again.csv"
    assert cli.main(["simulate", "--input", str(clipped), "--out", str(again)]) == 0
    assert _csv_rows(again) == rows
    assert capsys.readouterr().err == ""


def test_simulate_clips_a_generated_signal_too(tmp_path, capsys):
    out = tmp_path / "run.csv"
    assert cli.main(["simulate", "--input", "step", "--amplitude", "1.4", "--duration", "0.5", "--out", str(out)]) == 0
    u = [float(r[1]) for r in _csv_rows(out)[1:]]
    assert len(u) == 101 and max(u) == 1.0
    assert "max |u| = 1.4" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--model", "{tmp}/missing.xml"], "missing.xml: model file not found"),
        (["--input", "sawtooth"], "--input 'sawtooth'"),
        (["--input", "{tmp}/nofile.csv"], "nofile.csv: input file not found"),
        (["--input", "{tmp}/bad.csv"], "bad.csv:1: header must contain columns t,u"),
        (["--duration", "-1"], "duration = -1.0"),
        (["--out", "{tmp}/no/such/dir/run.csv"], "does not exist"),
        (["--out", "{tmp}/run.txt"], "expected a .csv or .mcap file"),
    ],
)
def test_simulate_bad_input_exits_2_with_one_line(tmp_path, capsys, args, message):
    (tmp_path / "bad.csv").write_text("time,command\n0,0\n")
    argv = ["simulate", "--out", str(tmp_path / "run.csv"), *[a.format(tmp=tmp_path) for a in args]]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_simulate_failure_keeps_an_existing_output(tmp_path):
    out = tmp_path / "run.csv"
    out.write_text("precious\n")
    assert cli.main(["simulate", "--input", "sawtooth", "--out", str(out)]) == 2
    assert out.read_text() == "precious\n"


def test_unknown_option_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as err:
        cli.main(["crosscheck", "--bogus"])
    assert err.value.code == 2


def test_crosscheck_console_script_passes_with_json():
    out = subprocess.run(["rotpend", "crosscheck", "--json"], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["passed"] is True
    assert {row["name"] for row in data["equilibria"]} == {"up_up", "up_down", "down_up", "down_down"}


@pytest.mark.parametrize(("content", "message"), [(None, "model file not found"), ("<mujoco>", "invalid MJCF")])
def test_crosscheck_bad_model_exits_2(tmp_path, capsys, content, message):
    path = tmp_path / "model.xml"
    if content is not None:
        path.write_text(content)
    assert cli.main(["crosscheck", "--model", str(path)]) == 2
    err = capsys.readouterr().err
    assert message in err and str(path) in err and "Traceback" not in err


def test_crosscheck_exits_1_when_a_check_fails(monkeypatch, capsys):
    """The analytic side built with a b1 2 % off: the CLI prints FAIL and exits 1 (trajectories left out for speed)."""
    real_read, real_crosscheck = cc.read_identifiable, cc.crosscheck

    def wrong_b1(spec):
        p = real_read(spec)
        return dataclasses.replace(p, b1=p.b1 * 1.02)

    monkeypatch.setattr(cc, "read_identifiable", wrong_b1)
    monkeypatch.setattr(cc, "crosscheck", functools.partial(real_crosscheck, n_random=200, trajectories=False))
    assert cli.main(["crosscheck"]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and "crosscheck: FAILED" in out


@pytest.fixture
def stiff_model(tmp_path):
    """The shipped model with link-1 damping 1000 N m s/rad: a valid MJCF whose motor-side pole,
    -b1/I1 ~ -9e4 rad/s, is far outside RK4's stable region at 2.5 ms (|lambda h| <= 2.785), so
    every simulation of it diverges within a few steps."""
    from twin.model import DEFAULT_MODEL

    text = DEFAULT_MODEL.read_text()
    assert text.count('<joint name="theta1" damping="5.33518"/>') == 1
    path = tmp_path / "stiff.xml"
    path.write_text(text.replace('<joint name="theta1" damping="5.33518"/>', '<joint name="theta1" damping="1000"/>'))
    return path


@pytest.mark.parametrize("command", [["simulate", "--out", "{tmp}/run.csv"], ["control", "none", "--duration", "1"]])
def test_a_diverging_simulation_exits_2_with_one_line(tmp_path, capsys, monkeypatch, stiff_model, command):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warning to MUJOCO_LOG.TXT in the working directory
    argv = [a.format(tmp=tmp_path) for a in command] + ["--model", str(stiff_model)]
    assert cli.main(argv) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("rotpend")]
    assert len(err) == 1 and "stiff.xml: the simulation diverged at t = " in err[0]
    assert not (tmp_path / "run.csv").exists()
