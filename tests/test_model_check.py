"""Every command loads its MJCF through one loader that refuses physically impossible values."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from identification.dataset import write_dataset
from identification.experiments import Experiment
from twin import cli
from twin.errors import ModelError, ParameterError
from twin.model import DEFAULT_MODEL, load_spec, spec_from_string

ACROBOT = Path(__file__).resolve().parent / "data" / "acrobot2.xml"
SHIPPED = DEFAULT_MODEL.read_text()


def _write(tmp_path: Path, text: str, name: str = "bad.xml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _negative_damping(tmp_path: Path) -> Path:
    return _write(tmp_path, SHIPPED.replace('damping="5.33518"', 'damping="-5.33518"'))


# (source text, old, new, the element and value the message must name)
IMPOSSIBLE = {
    "negative damping": ('damping="5.33518"', 'damping="-5.33518"', "joint 'theta1': damping = -5.33518"),
    "negative cubic damping": ('damping="4e-05"', 'damping="4e-05 0 -2"', "joint 'theta2': cubic damping = -2.0"),
    "negative quadratic damping": ('damping="4e-05"', 'damping="4e-05 -0.5"', "joint 'theta2': quadratic damping = -0.5"),
    "negative frictionloss": ('damping="4e-05"', 'damping="4e-05" frictionloss="-0.001"',
                              "joint 'theta2': frictionloss = -0.001"),
    "negative armature": ('damping="5.33518"', 'damping="5.33518" armature="-1e-06"',
                          "joint 'theta1': armature = -1e-06"),
    "negative time constant": ('dynprm="0.01"', 'dynprm="-0.01"', "actuator 'motor': filter time constant = -0.01"),
    "zero time constant": ('dynprm="0.01"', 'dynprm="0"', "actuator 'motor': filter time constant = 0.0"),
    "negative timestep": ('timestep="0.0025"', 'timestep="-0.0025"', "option timestep = -0.0025"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(IMPOSSIBLE))
def test_load_spec_refuses_impossible_values(tmp_path, case):
    old, new, named = IMPOSSIBLE[case]
    assert old in SHIPPED
    path = _write(tmp_path, SHIPPED.replace(old, new, 1))
    with pytest.raises(ParameterError) as err:
        load_spec(path)
    message = str(err.value)
    assert message.startswith(f"{path}: ")
    assert named in message
    assert "\n" not in message and "np.float64" not in message


def test_the_shipped_model_and_another_rig_load():
    assert load_spec().compile().nu == 1
    assert load_spec(ACROBOT).compile().nu == 2


def test_another_rigs_names_are_reported(tmp_path):
    text = ACROBOT.read_text().replace('damping="0.005"', 'damping="-0.005"')
    text = text.replace('<motor name="tau_shoulder"', '<general name="tau_shoulder" dyntype="filter" dynprm="-1"')
    path = _write(tmp_path, text)
    with pytest.raises(ParameterError) as err:
        load_spec(path)
    message = str(err.value)
    assert "joint 'q_elbow': damping = -0.005" in message
    assert "actuator 'tau_shoulder': filter time constant = -1.0" in message


def test_mass_refused_by_mujoco_keeps_element_and_line(tmp_path):
    path = _write(tmp_path, SHIPPED.replace('mass="0.2"', 'mass="-0.2"'))
    with pytest.raises(ModelError) as err:
        load_spec(path)
    message = str(err.value)
    assert "\n" not in message
    assert "Element name 'link1'" in message
    line = next(i for i, text in enumerate(SHIPPED.splitlines(), 1) if '<body name="link1"' in text)
    assert re.search(rf"line {line}\b", message)


def test_a_stored_model_text_is_checked_too():
    with pytest.raises(ParameterError, match=r"^log.mcap:model.xml: joint 'theta1': damping = -5.33518"):
        spec_from_string(SHIPPED.replace('damping="5.33518"', 'damping="-5.33518"'), source="log.mcap:model.xml")


def _one_line_exit_2(capsys, argv: list[str], named: str) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith(f"rotpend {argv[0]}: error: ")
    assert named in err[0]
    assert "Traceback" not in err[0]


def test_simulate_refuses_negative_damping(tmp_path, capsys):
    model = _negative_damping(tmp_path)
    out = tmp_path / "run.csv"
    _one_line_exit_2(capsys, ["simulate", "--model", str(model), "--duration", "1", "--out", str(out)],
                     f"{model}: joint 'theta1': damping = -5.33518")  # fmt: skip
    assert not out.exists()


@pytest.mark.parametrize("controller", ["lqr", "pid"])
def test_control_refuses_negative_damping(tmp_path, capsys, controller):
    model = _negative_damping(tmp_path)
    _one_line_exit_2(capsys, ["control", controller, "--model", str(model), "--duration", "1"],
                     f"{model}: joint 'theta1': damping = -5.33518")  # fmt: skip


@pytest.fixture
def dataset(tmp_path) -> Path:
    t = np.arange(200) * 0.005
    u = (0.2 * (t > 0.1)).reshape(-1, 1)
    runs = [Experiment(name=f"run{k}", kind="step", split=split, t=t, u=u, y=np.zeros((200, 2)))
            for k, split in enumerate(("train", "test"))]  # fmt: skip
    return write_dataset(tmp_path / "data", runs)


@pytest.mark.parametrize(
    "argv",
    [
        ["crosscheck", "--model", "{model}"],
        ["identify", "{data}", "--model", "{model}", "--out", "{tmp}/fit.xml"],
        ["arx", "{data}", "--model", "{model}"],
        ["compare", "{data}", "--model", "{model}"],
        ["diagnose", "{data}", "--model", "{model}"],
        ["add-effect", "dry_friction", "--model", "{model}", "--data", "{data}", "--out", "{tmp}/x.xml"],
        ["lab", "--model", "{model}", "--out", "{tmp}/lab"],
    ],
    ids=lambda argv: argv[0],
)
def test_every_model_command_refuses_negative_damping(tmp_path, capsys, dataset, argv):
    model = _negative_damping(tmp_path)
    argv = [a.format(model=model, data=dataset, tmp=tmp_path) for a in argv]
    _one_line_exit_2(capsys, argv, f"{model}: joint 'theta1': damping = -5.33518")


def test_replay_refuses_negative_damping(tmp_path, capsys):
    log = tmp_path / "run.mcap"
    assert cli.main(["control", "pid", "--duration", "0.05", "--log", str(log)]) == 0
    capsys.readouterr()
    model = _negative_damping(tmp_path)
    _one_line_exit_2(capsys, ["replay", str(log), "--model", str(model)], f"{model}: joint 'theta1': damping")
