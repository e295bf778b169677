"""The CLI on another rig's MJCF (tests/data/acrobot2.xml) with a column map, as docs/dataset-format.md shows."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from identification.experiments import Experiment, compile_for, predict
from twin.cli import main

ACROBOT = Path(__file__).parent / "data" / "acrobot2.xml"
MANIFEST = """[dataset.columns]
time = "time_s"
inputs = { T1 = "tau_shoulder", T2 = "tau_elbow" }
outputs = { phi1 = "q_shoulder", phi2 = "q_elbow" }

[[experiment]]
name = "run_01"
file = "run_01.csv"
kind = "sine"
"""


def test_compare_reads_a_dataset_against_the_model_it_is_given(tmp_path, capsys):
    spec = mujoco.MjSpec.from_file(str(ACROBOT))
    t = np.arange(400) * 0.005
    u = np.column_stack([0.05 * np.sin(2 * t), 0.01 * np.sin(3 * t)])
    probe = Experiment("p", "other", t, u, np.zeros((len(t), 2)), inputs=("tau_shoulder", "tau_elbow"),
                       outputs=("q_shoulder", "q_elbow"))  # fmt: skip
    y = predict(compile_for(spec, probe), [probe])[0]
    rows = "\n".join(f"{a:.17g},{b:.17g},{c:.17g},{d:.17g},{e:.17g}" for a, (b, c), (d, e) in zip(t, u, y, strict=True))
    (tmp_path / "run_01.csv").write_text("time_s,T1,T2,phi1,phi2\n" + rows + "\n")
    (tmp_path / "dataset.toml").write_text(MANIFEST)
    assert main(["compare", str(tmp_path), "--model", str(ACROBOT), "--initial", "rest"]) == 0
    lines = [line.split() for line in capsys.readouterr().out.splitlines() if line.startswith("run_01")]
    assert [line[3] for line in lines] == ["q_shoulder", "q_elbow"]
    # the data were simulated on this model from rest: the model reproduces them to round-off
    assert [float(line[4]) for line in lines] == [0.0, 0.0]
