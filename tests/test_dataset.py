"""identification.dataset: round trip, validation errors naming file/line, the generic column map."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest

from identification.dataset import load_dataset, write_dataset
from identification.experiments import Experiment, compile_for, predict
from twin.errors import DatasetError

DATA = Path(__file__).parent / "data"
N = 100


def _exp(name: str, kind: str = "sine", **kw) -> Experiment:
    t = np.arange(N) * 0.005
    return Experiment(name, kind, t, 0.1 * np.sin(t)[:, None], np.column_stack([0.1 * t, -0.2 * t]), **kw)


def _write(tmp_path: Path, csv: str, extra: str = "") -> Path:
    (tmp_path / "a.csv").write_text(csv)
    (tmp_path / "dataset.toml").write_text(
        f'[[experiment]]\nname = "a"\nfile = "a.csv"\nkind = "sine"\n{extra}'
    )
    return tmp_path


def _csv(rows: list[tuple[float, ...]], header: str = "t,u,theta1,theta2") -> str:
    return header + "\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in rows) + "\n"


GOOD = [(k * 0.005, 0.0, 0.1 * k, 0.0) for k in range(10)]


def test_round_trip_and_split_assignment(tmp_path):
    exps = [_exp(f"s{i}", split="train") for i in range(3)]
    exps.append(_exp("held", "free_swing", fixed={"theta1": -math.pi}, controller=None))
    write_dataset(tmp_path, exps)
    ds = load_dataset(tmp_path)
    for a, b in zip(exps, ds.experiments, strict=True):
        assert np.array_equal(a.t, b.t) and np.array_equal(a.u, b.u) and np.array_equal(a.y, b.y)
        assert a.fixed == b.fixed
    text = (tmp_path / "dataset.toml").read_text().replace('split = "train"\n', "")
    (tmp_path / "dataset.toml").write_text(text)
    splits = [e.split for e in load_dataset(tmp_path).experiments]
    assert splits == ["train", "train", "test", "train"]  # every third of a kind


@pytest.mark.parametrize(
    ("csv", "extra", "match", "where"),
    [
        (_csv([r[:3] for r in GOOD], "t,u,theta1"), "", "missing column", "a.csv:1"),
        (_csv([*GOOD[:4], (0.02, 0.0, float("nan"), 0.0), *GOOD[5:]]), "", "non-finite", "a.csv:6"),
        (_csv([*GOOD[:4], (0.01, 0.0, 0.0, 0.0), *GOOD[5:]]), "", "not increasing", "a.csv:6"),
        (_csv([*GOOD[:4], (0.015, 0.0, 0.4, 0.0), *GOOD[5:]]), "", "repeats", "a.csv:6"),
        (_csv([(k * 0.01, 0.0, 0.001 * k, 0.0) for k in range(10)]), "[dataset]\nh = 0.005\n", "dataset.h", "a.csv:3"),
        (_csv(GOOD), "resample = -0.005\n", "resample", "dataset.toml:5"),
        (_csv([(k * 0.005, 0.0, 18.0 * k, 0.0) for k in range(10)]), "", "degrees", "a.csv"),
        (_csv(GOOD), "fixed = { theta7 = 0.0 }\n", "theta7", "dataset.toml:5"),
        (_csv(GOOD), "fixed = { theta1 = -180.0 }\n", "degrees", "dataset.toml:5"),
        (_csv(GOOD), 'kind2 = "x"\n', "unknown field", "dataset.toml:1"),
        (_csv([(k * 0.005, 1.5, 0.0, 0.0) for k in range(10)]), "", "ctrlrange", "a.csv:2"),
        (
            _csv(GOOD),
            '[[experiment]]\nname = "a"\nfile = "a.csv"\nkind = "sine"\n',
            "duplicate",
            "dataset.toml:6",
        ),
    ],
)
def test_bad_datasets_are_refused(tmp_path, csv, extra, match, where):
    _write(tmp_path, csv, extra)
    with pytest.raises(DatasetError, match=match) as info:
        load_dataset(tmp_path)
    assert where in str(info.value)


def test_voltages_are_calibrated_on_import(tmp_path):
    from twin.sensors import SensorChain, voltage

    gamma1 = 4.9 / (2 * math.pi)  # one turn spans the whole range, so unwrapping is exact
    chain = SensorChain(gamma0=3.479, gamma1=gamma1)
    t = np.arange(200) * 0.005
    theta = -math.pi + 2.0 * np.sin(3 * t)  # crosses the voltage wrap
    v = voltage(chain, theta)
    rows = [(ti, 0.0, vi, vi) for ti, vi in zip(t, v, strict=True)]
    (tmp_path / "a.csv").write_text(_csv(rows, "t,u,v1,v2"))
    (tmp_path / "dataset.toml").write_text(
        '[dataset.columns]\ninputs = { u = "motor" }\nvoltages = { v1 = "theta1", v2 = "theta2" }\n'
        f"[dataset.calibration.theta1]\ngamma = [3.479, {gamma1!r}]\n"
        f"[dataset.calibration.theta2]\ngamma = [3.479, {gamma1!r}]\n"
        '[[experiment]]\nname = "a"\nfile = "a.csv"\nkind = "sine"\ninitial = { theta1 = -3.14, theta2 = -3.14 }\n'
    )
    y = load_dataset(tmp_path).experiments[0].y
    assert np.abs(y[:, 0] - theta).max() < 1e-12


def test_column_map_on_a_second_mjcf(tmp_path):
    spec = mujoco.MjSpec.from_file(str(DATA / "acrobot2.xml"))
    t = np.arange(300) * 0.005
    u = np.column_stack([0.5 * np.sin(2 * t), 0.2 * np.cos(3 * t)])
    probe = Experiment("p", "other", t, u, np.zeros((len(t), 2)), inputs=("tau_shoulder", "tau_elbow"),
                       outputs=("q_shoulder", "q_elbow"))  # fmt: skip
    y = predict(compile_for(spec, probe), [probe])[0]
    rows = [(ti, a, b, c, d) for ti, (a, b), (c, d) in zip(t, u, y, strict=True)]
    (tmp_path / "run.csv").write_text(_csv(rows, "time_s,T1,T2,phi1,phi2"))
    (tmp_path / "dataset.toml").write_text(
        '[dataset.columns]\ntime = "time_s"\ninputs = { T1 = "tau_shoulder", T2 = "tau_elbow" }\n'
        'outputs = { phi1 = "q_shoulder", phi2 = "q_elbow" }\n'
        '[[experiment]]\nname = "run"\nfile = "run.csv"\nkind = "other"\n'
    )
    ds = load_dataset(tmp_path, model_spec=spec)
    exp = ds.experiments[0]
    assert exp.inputs == ("tau_shoulder", "tau_elbow") and exp.outputs == ("q_shoulder", "q_elbow")
    again = predict(compile_for(spec, exp), [exp])[0]
    assert np.abs(again - exp.y).max() < 1e-12
    with pytest.raises(DatasetError, match="not in the model"):
        load_dataset(tmp_path)  # against the rotpend model the names do not exist


def test_a_twin_mcap_log_imports_as_an_experiment(tmp_path: Path) -> None:
    """A closed-loop log written by the twin loads with the angles the controller saw and u applied."""
    from twin.controllers import make_controller
    from twin.logging import LoopLogger
    from twin.loop import run_loop
    from twin.model import Twin

    log = tmp_path / "run.mcap"
    result = run_loop(Twin.from_file(), make_controller("lqr"), x0=np.array([0.0, 0.0, 0.1, 0.0, 0.0]),
                      duration=1.0, logger=LoopLogger(log))
    (tmp_path / "dataset.toml").write_text(
        '[[experiment]]\nname = "lqr_run"\nfile = "run.mcap"\nkind = "closed_loop"\nsplit = "test"\n'
        'controller = { name = "lqr" }\n'
    )
    exp = load_dataset(tmp_path).experiments[0]
    np.testing.assert_array_equal(exp.t, result.t)
    np.testing.assert_array_equal(exp.u[:, 0], result.u_applied)
    np.testing.assert_array_equal(exp.y, result.y)


def test_a_closed_loop_record_may_spin_link_1_for_many_turns(tmp_path):
    """A controller that lost the pendulum spins link 1: more than 4 pi is not degrees there."""
    t = np.arange(0, 2, 0.005)
    spin = np.column_stack([-math.pi + 7.0 * t, 0.1 * np.sin(t)])  # 7 rad/s: 14 rad in 2 s
    runs = [Experiment(name=name, kind=kind, t=t, u=np.zeros((len(t), 1)), y=spin, split="train",
                       controller={"name": "lqr"} if kind == "closed_loop" else None)
            for name, kind in (("record", "closed_loop"), ("chirp", "chirp"))]
    write_dataset(tmp_path / "a", runs[:1])
    (exp,) = load_dataset(tmp_path / "a").experiments
    assert np.ptp(exp.y[:, 0]) == pytest.approx(7.0 * t[-1], rel=1e-9)
    write_dataset(tmp_path / "b", runs[1:])
    with pytest.raises(DatasetError, match="degrees"):
        load_dataset(tmp_path / "b")


@pytest.fixture(scope="module")
def lab_data(tmp_path_factory):
    from identification.lab import make_lab_dataset

    return make_lab_dataset(tmp_path_factory.mktemp("lab") / "data", seed=0)


def test_every_virtual_lab_run_loads(lab_data):
    experiments = load_dataset(lab_data).experiments
    assert len(experiments) == 30
    assert {e.kind for e in experiments} >= {"free_swing", "step", "chirp", "closed_loop"}


def test_a_small_closed_loop_record_in_degrees_is_refused(lab_data, tmp_path):
    """The lab's LQR record (a few degrees about up-up) spans less than 4 pi in degrees too; its
    sensor step (0.088 per count of 2 pi / 4096 rad) gives the unit away."""
    record = load_dataset(lab_data)["closed_loop_01"]
    degrees = replace(record, y=np.degrees(record.y))
    assert np.ptp(degrees.y) < 4 * math.pi
    write_dataset(tmp_path / "rad", [record])
    assert load_dataset(tmp_path / "rad")["closed_loop_01"].kind == "closed_loop"
    write_dataset(tmp_path / "deg", [degrees])
    with pytest.raises(DatasetError, match=r"closed_loop_01\.csv: column 'theta1' steps by 0\.08789.*degrees"):
        load_dataset(tmp_path / "deg")


def test_a_run_in_degrees_among_runs_in_rad_is_refused_by_its_step(tmp_path):
    """A 16-bit encoder read in degrees steps by 0.0055, finer than any coarse-sensor bound; the
    dataset's other runs, on the same sensor, step 57 times finer."""
    q = 2 * math.pi / 2**16
    t = np.arange(0, 4, 0.005)
    runs = [
        Experiment(f"s{i}", "sine", t, 0.2 * np.sin(t)[:, None],
                   q * np.round(np.column_stack([-math.pi + 0.05 * np.sin((1 + i) * t), 0.03 * np.sin(3 * t)]) / q),
                   split="train")
        for i in range(4)
    ]  # fmt: skip
    write_dataset(tmp_path / "rad", runs)
    assert len(load_dataset(tmp_path / "rad").experiments) == 4
    runs[2] = replace(runs[2], y=np.degrees(runs[2].y))
    assert np.ptp(runs[2].y[:, 1]) < 4 * math.pi
    write_dataset(tmp_path / "deg", runs)
    with pytest.raises(DatasetError, match=r"s2\.csv: column 'theta1' steps by .* 57\.3 times.*degrees"):
        load_dataset(tmp_path / "deg")
