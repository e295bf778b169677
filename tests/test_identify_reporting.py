"""identify's report: a stage with nothing to fit says so once, a parameter that ends on a bound is
marked in the table and the JSON; the dataset is read against --model; bad inputs of another rig
in one line."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np

from identification import cmd_identify, identify_output, staged
from identification.dataset import write_dataset
from identification.experiments import Experiment, compile_for, predict
from twin.cli import main
from twin.model import load_spec
from twin.parameters import read_parameters, write_parameters

H = 0.005
NOISE = 1.5e-3
ACROBOT = Path(__file__).parent / "data" / "acrobot2.xml"


def _swings(spec, *, seed=0, seconds=2.0):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, H)
    n = len(t)
    out = []
    for k, a0 in enumerate((math.pi / 4, -3 * math.pi / 4, 2.0)):
        e = Experiment(name=f"swing_{k}", kind="free_swing", t=t, u=np.zeros((n, 1)),
                       y=np.column_stack([np.full(n, -math.pi), np.full(n, a0)]), fixed={"theta1": -math.pi},
                       split="test" if k == 2 else "train")  # fmt: skip
        (y,) = predict(compile_for(spec, e), [e])
        y[:, 1] += NOISE * rng.standard_normal(n)
        out.append(Experiment(name=e.name, kind=e.kind, t=t, u=e.u, y=y, fixed=e.fixed, split=e.split))
    return out


def _with_b2(b2):
    spec = load_spec()
    write_parameters(spec, replace(read_parameters(spec), b2=b2))
    return spec


def test_a_parameter_that_runs_to_its_bound_is_marked():
    # link-2 damping 1e-3 N m s/rad in the plant, the model's start 1e-7: b2/P2 may grow 100x from
    # its floor of 1e-3 1/s, to 0.1 1/s, while the plant's is ~2 1/s: the fit ends on the bound
    data = _swings(_with_b2(1e-3))
    result = staged.identify(_with_b2(1e-7), data, initialize=False, groups=("swing",), tables=False,
                             max_nfev=6, quiet=True, mirror=False)  # fmt: skip
    assert len(result.stages) == 1
    assert result.stages[0].at_bound == {"b2/P2": "upper"}
    assert result.at_bound() == {"b2/P2": "upper"}
    marked = [line for line in identify_output.format_result(result).splitlines() if "[at upper bound]" in line]
    assert len(marked) == 1 and marked[0].split()[0] == "b2/P2"
    doc = identify_output.result_dict(result)
    assert doc["at_bound"] == {"b2/P2": "upper"} and doc["stages"][0]["at_bound"] == {"b2/P2": "upper"}
    json.dumps(doc)


def test_a_fit_inside_its_bounds_marks_nothing():
    data = _swings(load_spec())
    result = staged.identify(load_spec(), data, initialize=False, groups=("swing",), tables=False,
                             max_nfev=4, quiet=True, mirror=False)  # fmt: skip
    assert result.at_bound() == {} and "bound]" not in identify_output.format_result(result)


def test_stages_without_runs_of_their_kinds_say_so_once(tmp_path, capsys):
    write_dataset(tmp_path / "data", _swings(load_spec(), seconds=1.5))
    code = main(["identify", str(tmp_path / "data"), "--out", str(tmp_path / "f.xml"), "--max-iterations", "2",
                 "--no-polish"])  # fmt: skip
    assert code == 0
    captured = capsys.readouterr()
    text = captured.out + captured.err
    skipped = [line for line in text.splitlines() if "skipped" in line]
    assert skipped == [
        "stage 2 motor: steps, theta2 held (seed Tables 2, 7): skipped, no train runs with theta2 held",
        "stage 3 link 1: unconstrained runs (seed Tables 3, 8): skipped, no unconstrained open-loop train runs",
    ]
    main(["identify", str(tmp_path / "data"), "--out", str(tmp_path / "f.xml"), "--max-iterations", "2",
          "--no-polish", "--json", "--quiet"])  # fmt: skip
    doc = json.loads(capsys.readouterr().out)
    assert [s["why"] for s in doc["skipped"]] == ["no train runs with theta2 held", "no unconstrained open-loop train runs"]


# -- another rig ----------------------------------------------------------------------------------
MANIFEST = """[dataset.columns]
time = "time_s"
inputs = { T1 = "tau_shoulder", T2 = "tau_elbow" }
outputs = { phi1 = "q_shoulder", phi2 = "q_elbow" }
"""


def _acrobot_dataset(folder: Path) -> Path:
    folder.mkdir()
    spec = mujoco.MjSpec.from_file(str(ACROBOT))
    t = np.arange(400) * 0.005
    entries = []
    for k, split in enumerate(("train", "train", "test")):
        u = np.column_stack([0.05 * np.sin((2 + k) * t), 0.01 * np.sin(3 * t)])
        probe = Experiment("p", "other", t, u, np.zeros((len(t), 2)), inputs=("tau_shoulder", "tau_elbow"),
                           outputs=("q_shoulder", "q_elbow"))  # fmt: skip
        y = predict(compile_for(spec, probe), [probe])[0]
        rows = "\n".join(",".join(f"{v:.17g}" for v in row) for row in np.column_stack([t, u, y]))
        (folder / f"run_{k}.csv").write_text("time_s,T1,T2,phi1,phi2\n" + rows + "\n")
        entries.append(f'[[experiment]]\nname = "run_{k}"\nfile = "run_{k}.csv"\nkind = "sine"\nsplit = "{split}"\n')
    (folder / "dataset.toml").write_text(MANIFEST + "\n" + "\n".join(entries))
    return folder


def test_identify_reads_the_dataset_against_its_model(tmp_path):
    data = _acrobot_dataset(tmp_path / "data")
    experiments = cmd_identify._load(data, load_spec(ACROBOT))
    assert [e.outputs for e in experiments] == [("q_shoulder", "q_elbow")] * 3


def _one_line_error(capsys, argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_diagnose_and_add_effect_refuse_a_missing_priors_model_in_one_line(tmp_path, capsys):
    data = _acrobot_dataset(tmp_path / "data")
    priors = tmp_path / "nowhere.xml"
    for argv in (["diagnose", str(data), "--model", str(ACROBOT), "--priors", str(priors), "--quiet"],
                 ["add-effect", "dry_friction", "--joint", "q_elbow", "--model", str(ACROBOT), "--data", str(data),
                  "--priors", str(priors), "--out", str(tmp_path / "o.xml"), "--quiet"]):  # fmt: skip
        line = _one_line_error(capsys, argv)
        assert f"{priors}: model file not found" in line, line
    assert not (tmp_path / "o.xml").exists()


def test_identify_refuses_the_shipped_rigs_tables_on_another_rig_in_one_line(tmp_path, capsys):
    data = _acrobot_dataset(tmp_path / "data")
    line = _one_line_error(capsys, ["identify", str(data), "--model", str(ACROBOT), "--start", "table9",
                                    "--out", str(tmp_path / "f.xml")])  # fmt: skip
    assert "--start table9: the shipped rig's values do not apply to" in line and "acrobot2" in line, line
