"""The CLI reports bad input (the project's error types, OSError) in one line with exit code 2; any
other exception is a bug and keeps its traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from identification.dataset import write_dataset
from identification.experiments import Experiment
from twin import cli
from twin import cmd_simulate as simulate_command
from twin.errors import ControllerError, DatasetError, LogError, ModelError, OptionError, ParameterError
from twin.model import DEFAULT_MODEL

SHIPPED = DEFAULT_MODEL.read_text()


def _one_line(capsys, argv: list[str]) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"rotpend {argv[0]}: error: ")
    return err[0]


@pytest.mark.parametrize("bug", [ValueError("bug"), RuntimeError("bug"), TypeError("bug"), KeyError("bug")])
def test_a_bug_propagates(monkeypatch, bug):
    def run(_args):
        raise bug

    monkeypatch.setattr(simulate_command, "run", run)
    with pytest.raises(type(bug), match="bug"):
        cli.main(["simulate", "--out", "run.csv"])


def test_a_bug_shows_its_traceback():
    code = (
        "import sys\n"
        "import twin.cmd_simulate as command\n"
        "def run(args):\n"
        "    raise ValueError('bug in run')\n"
        "command.run = run\n"
        "from twin.cli import main\n"
        "sys.exit(main(['simulate', '--out', 'run.csv']))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 1
    assert "Traceback (most recent call last)" in out.stderr
    assert "ValueError: bug in run" in out.stderr
    assert "rotpend simulate: error" not in out.stderr


@pytest.mark.parametrize(
    "error",
    [ModelError("a.xml: x\ny"), ParameterError("p = 1\nq"), DatasetError("d", path="data.toml", line=3),
     LogError("l"), ControllerError("c"), OptionError("--o"), FileNotFoundError(2, "No such file", "f.csv")],
    ids=lambda e: type(e).__name__,
)  # fmt: skip
def test_domain_errors_are_one_line_with_exit_2(monkeypatch, capsys, error):
    def run(_args):
        raise error

    monkeypatch.setattr(simulate_command, "run", run)
    line = _one_line(capsys, ["simulate", "--out", "run.csv"])
    expected = {"ModelError": "a.xml: x; y", "ParameterError": "p = 1; q", "DatasetError": "data.toml:3: d",
                "LogError": "l", "ControllerError": "c", "OptionError": "--o",
                "FileNotFoundError": "[Errno 2] No such file: 'f.csv'"}  # fmt: skip
    assert line == f"rotpend simulate: error: {expected[type(error).__name__]}"


@pytest.mark.parametrize(
    ("text", "kept"),
    [
        ("<mujoco>\n<worldbody>\n<body name='a'>\n</worldbody>\n</mujoco>\n", "Line number=3"),
        ("not xml", "Line number=1"),
        ("<mujoco><worldbody><body><joint damping='x'/></body></worldbody></mujoco>", "line 1"),
    ],
    ids=["mismatched element", "not xml", "bad attribute"],
)
def test_a_bad_mjcf_keeps_mujocos_line_number(tmp_path, capsys, text, kept):
    path = tmp_path / "bad.xml"
    path.write_text(text)
    line = _one_line(capsys, ["crosscheck", "--model", str(path)])
    assert str(path) in line and "invalid MJCF" in line
    assert kept in line


def test_a_compile_error_keeps_the_element_and_its_line(tmp_path, capsys):
    path = tmp_path / "bad.xml"
    path.write_text(SHIPPED.replace('mass="0.087972"', 'mass="-1"'))
    line = _one_line(capsys, ["simulate", "--model", str(path), "--out", str(tmp_path / "o.csv")])
    body_line = next(i for i, t in enumerate(SHIPPED.splitlines(), 1) if '<body name="link2"' in t)
    assert f"Element name 'link2', id 2, line {body_line}" in line


def test_a_decreasing_time_is_reported_in_plain_numbers(tmp_path, capsys):
    t = np.arange(60) * 0.005
    runs = [Experiment(name="run1", kind="step", t=t, u=np.zeros((60, 1)), y=np.zeros((60, 2)))]
    folder = write_dataset(tmp_path / "data", runs)
    csv = folder / "run1.csv"
    rows = csv.read_text().splitlines()
    rows[51] = rows[51].replace(rows[51].split(",")[0], "0.245", 1)  # sample 50 is t = 0.25
    csv.write_text("\n".join(rows) + "\n")
    line = _one_line(capsys, ["compare", str(folder), "--model", str(DEFAULT_MODEL)])
    assert "np." not in line
    assert "t = 0.245 after 0.245" in line or "t = 0.245 after 0.25" in line


def _dataset(tmp_path: Path) -> Path:
    t = np.arange(100) * 0.005
    runs = [Experiment(name=f"r{k}", kind="step", split=s, t=t, u=np.zeros((100, 1)), y=np.zeros((100, 2)))
            for k, s in enumerate(("train", "test"))]  # fmt: skip
    return write_dataset(tmp_path / "data", runs)


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["simulate", "--duration", "0", "--out", "{tmp}/o.csv"], "duration = 0.0"),
        (["simulate", "--input", "{tmp}/missing.csv", "--out", "{tmp}/o.csv"], "missing.csv"),
        (["control", "pid", "--set", "P"], "--set 'P'"),
        (["control", "pid", "--set", "P=[1, 2]"], "setting P = [1, 2]"),
        (["control", "pid", "--set", "P=abc"], "--set 'P=abc'"),
        (["control", "pid", "--set", "N=-1"], "PID N = -1.0"),
        (["control", "lqr", "--set", "R=0"], "R = 0.0"),
        (["control", "lqr", "--set", "Q=3"], "setting Q = 3"),
        (["control", "pid", "--disturbance", "kick:1"], "disturbance 'kick:1'"),
        (["control", "pid", "--disturbance", "impulse:x:1"], "numbers expected"),
        (["control", "pid", "--disturbance", "impulse:1:1:elbow"], "joint 'elbow'"),
        (["control", "pid", "--duration", "-1"], "duration = -1.0"),
        (["control", "pid", "--log", "{tmp}/run.txt"], "--log"),
        (["replay", "{tmp}/none.mcap"], "none.mcap"),
        (["identify", "{data}", "--out", "{tmp}/f.xml", "--reference", "P9"], "--reference 'P9'"),
        (["arx", "{data}", "--orders", "2", "2", "1", "--select"], "--orders and --select"),
        (["arx", "{data}", "--plot", "{tmp}/p.jpg"], "--plot"),
        (["diagnose", "{data}", "--model", "{model}", "--priors", "{tmp}/none.xml"], "none.xml: model file not found"),
        (["improve", "{data}", "--model", "{model}", "--out", "{tmp}/r", "--max-effects", "-1"], "--max-effects -1"),
        (["improve", "{data}", "--model", "{model}", "--out", "{model}"], "not a folder"),
        (["improve", "{data}", "--model", "{model}", "--out", "{tmp}/r", "--effects", "dry,backlash"], "unknown effect 'dry'"),
        (["diagnose", "{data}", "--model", "{model}", "--effects", "friction"], "unknown effect 'friction'"),
        (["add-effect", "dry_friction", "--value", "nan", "--model", "{model}", "--data", "{data}",
          "--out", "{tmp}/o.xml"], "--value nan"),
        (["lab", "--out", "{tmp}/lab", "--effect", "dry_friction"], "expected NAME=VALUE"),
        (["lab", "--out", "{tmp}/lab", "--effect", "dry_friction=lots"], "must be a number"),
        (["demo", "--out", "{model}"], "not a folder"),
    ],
    ids=lambda v: " ".join(v[:3]) if isinstance(v, list) else None,
)  # fmt: skip
def test_bad_options_are_one_line_errors(tmp_path, capsys, argv, named):
    fill = {"tmp": tmp_path, "data": _dataset(tmp_path), "model": DEFAULT_MODEL}
    line = _one_line(capsys, [a.format(**fill) for a in argv])
    assert named in line
    assert "np.float64" not in line and "array(" not in line


def test_show_and_one_line_format_for_a_message():
    from twin.errors import one_line, show

    assert show(np.float64(0.245)) == "0.245"
    assert show(np.int64(3)) == "3"
    assert show(np.array([0.1, np.nan])) == "[0.1, nan]"
    assert show((np.float64(1.5), 2)) == "(1.5, 2)"
    assert show("theta1") == "'theta1'"
    assert one_line("XML parse error 8:\nError=XML_ERROR_PARSING_TEXT Line number=1\n") == (
        "XML parse error 8: Error=XML_ERROR_PARSING_TEXT Line number=1"
    )
    assert one_line("Error: bad\nElement name 'link1', id 1, line 41") == "Error: bad; Element name 'link1', id 1, line 41"


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["control", "pid", "--seed", "-1"], "argument --seed: '-1': a seed must be an integer >= 0"),
        (["lab", "--out", "lab", "--seed", "-3"], "argument --seed: '-3'"),
        (["simulate", "--out", "o.csv", "--initial", "nan", "0"], "argument --initial: 'nan': must be a finite number"),
        (["simulate", "--out", "o.csv", "--amplitude", "inf"], "argument --amplitude: 'inf'"),
        (["control", "lqr", "--initial", "0", "nan"], "argument --initial: 'nan'"),
    ],
    ids=lambda v: " ".join(v[:2]) if isinstance(v, list) else None,
)
def test_impossible_option_values_are_argparse_errors(capsys, argv, named):
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert named in err.strip().splitlines()[-1] and "Traceback" not in err
