"""The torque-rig virtual lab (identification.rig_lab) on tests/data/torque_pendulum.xml."""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import mujoco
import numpy as np
import pytest

from identification import rig_lab
from identification.dataset import load_dataset
from twin.cli import main
from twin.model import fix_joints, load_spec

DATA = Path(__file__).parent / "data"
PENDULUM = DATA / "torque_pendulum.xml"
ACROBOT = DATA / "acrobot2.xml"
HEADER = "time,tau_shoulder,tau_elbow,q_shoulder,q_elbow"
# one reading's spread: the encoder noise and the quantization's uniform error (count^2 / 12)
READING_SIGMA = math.hypot(rig_lab.ANGLE_NOISE, 2 * math.pi / rig_lab.ENCODER_COUNTS / math.sqrt(12))


@pytest.fixture(scope="module")
def jittered(tmp_path_factory) -> Path:
    return rig_lab.make_rig_dataset(tmp_path_factory.mktemp("rig") / "jittered", model=PENDULUM, seed=0)


@pytest.fixture(scope="module")
def regular(tmp_path_factory) -> Path:
    return rig_lab.make_rig_dataset(tmp_path_factory.mktemp("rig") / "regular", model=PENDULUM, seed=0,
                                    regular=True)  # fmt: skip


def _runs(folder: Path) -> list[tuple[dict, np.ndarray]]:
    manifest = tomllib.loads((folder / "dataset.toml").read_text())
    return [(e, np.loadtxt(folder / e["file"], delimiter=",", skiprows=1)) for e in manifest["experiment"]]


def _truth(folder: Path) -> dict:
    return tomllib.loads(rig_lab.truth_paths(folder)[0].read_text())


def test_the_dataset_is_nine_logger_files_with_a_column_map(jittered):
    manifest = tomllib.loads((jittered / "dataset.toml").read_text())
    assert manifest["dataset"]["columns"] == {
        "time": "time",
        "inputs": {"tau_shoulder": "shoulder_torque", "tau_elbow": "elbow_torque"},
        "outputs": {"q_shoulder": "shoulder", "q_elbow": "elbow"},
    }
    assert "h" not in manifest["dataset"]  # the samples are not on a grid
    runs = _runs(jittered)
    assert len(runs) == 9
    assert {e["kind"] for e, _ in runs} == {"free_swing", "chirp", "other", "waveform"}
    assert [e["name"] for e, _ in runs if e["split"] == "test"] == ["swing_03", "chirp_03", "multisine_02"]
    for entry, table in runs:
        assert (jittered / entry["file"]).read_text().splitlines()[0] == HEADER
        assert table.shape[1] == 5 and np.all(np.isfinite(table))
        assert 6.0 <= table[-1, 0] < 10.01


def test_regular_timestamps_load_against_the_rigs_own_model(regular):
    dataset = load_dataset(regular, model_spec=load_spec(PENDULUM))
    assert len(dataset.experiments) == 9
    for exp in dataset.experiments:
        assert exp.inputs == ("shoulder_torque", "elbow_torque")
        assert exp.outputs == ("shoulder", "elbow")
        assert exp.h == pytest.approx(rig_lab.NOMINAL_PERIOD, rel=1e-9)
    assert len(dataset.test) == 3


def test_the_logger_steps_jitter_within_1_2_to_8_4_ms_in_whole_microseconds(jittered):
    runs = _runs(jittered)
    assert len(runs) == 9
    t = np.concatenate([table[:, 0] for _, table in runs])
    steps = np.concatenate([np.diff(table[:, 0]) for _, table in runs]) * 1e6
    assert np.all(np.abs(t * 1e6 - np.round(t * 1e6)) < 1e-3)
    assert steps.min() >= 1200 - 1e-3 and steps.max() <= 8400 + 1e-3
    assert steps.min() < 1300 and steps.max() > 8300  # the outliers reach both ends
    assert abs(np.median(steps) - 5000) < 50  # around the nominal period


def test_the_truth_lies_beside_the_dataset_and_holds_every_hidden_effect(jittered):
    truth_toml, truth_xml = rig_lab.truth_paths(jittered)
    assert truth_toml.parent == jittered.parent and not list(jittered.glob("*truth*"))
    truth = _truth(jittered)
    effects = {(e["name"], e["joint"]): e for e in truth["effect"]}
    assert set(effects) == {("dry_friction", "shoulder"), ("dry_friction", "elbow"), ("armature", "elbow"),
                            ("atan_friction", "shoulder")}  # fmt: skip
    params = truth["parameters"]
    # the elbow carries the lower link only: its gravity torque is m g c of that link
    mgc_elbow = params["lower.mass"] * 9.81 * abs(params["lower.com"][2])
    assert effects["dry_friction", "elbow"]["value"] == pytest.approx(rig_lab.FRICTION_SHARE[1] * mgc_elbow)
    assert effects["atan_friction", "shoulder"]["v0"] == rig_lab.ATAN_V0
    assert truth["coulomb_equivalent"]["shoulder"] == pytest.approx(
        effects["dry_friction", "shoulder"]["value"] + effects["atan_friction", "shoulder"]["value"]
    )
    factors = np.array(list(truth["factors"].values()))
    assert len(factors) == 8 and np.all(np.abs(factors - 1) <= rig_lab.PERTURBATION)
    model = mujoco.MjModel.from_xml_path(str(truth_xml))  # the truth loads in plain mujoco
    shoulder, elbow = (model.joint(n).id for n in ("shoulder", "elbow"))
    assert model.dof_frictionloss[shoulder] == effects["dry_friction", "shoulder"]["value"]  # exact MJCF
    assert model.dof_frictionloss[elbow] == effects["dry_friction", "elbow"]["value"]
    assert model.dof_armature[elbow] == effects["armature", "elbow"]["value"]
    assert model.dof_armature[shoulder] == 0.0
    nominal = mujoco.MjModel.from_xml_path(str(PENDULUM))  # the published model has neither
    assert not nominal.dof_frictionloss.any() and not nominal.dof_armature.any()


def test_the_recorded_torques_are_the_applied_ones_within_the_sensor_noise(jittered):
    spec = load_spec(PENDULUM)
    rig = rig_lab.Rig.from_spec(spec)
    plant, _ = rig_lab.true_plant(spec, seed=0)
    runs = rig_lab.plan(rig, rig_lab.gravity_torques(plant.compile()), seed=0)
    recorded = _runs(jittered)
    assert len(recorded) == len(runs) == 9
    errors = np.concatenate([table[:, 1:3] - run.torque(table[:, 0]) for run, (_, table) in
                             zip(runs, recorded, strict=True)])  # fmt: skip
    # ~29,000 readings: the sample std is within 1 % of sigma (1 / sqrt(2 N)), the mean within
    # 4 sigma / sqrt(N) = 0.05 mN m; the 0.1 mN m rounding adds 0.03 mN m rms
    assert errors.std() == pytest.approx(rig_lab.TORQUE_NOISE, rel=0.03)
    assert abs(errors.mean()) < 4 * rig_lab.TORQUE_NOISE / math.sqrt(errors.size)
    assert np.abs(errors).max() < 5.5 * rig_lab.TORQUE_NOISE


def test_the_same_seed_writes_the_same_bytes(jittered, tmp_path):
    again = rig_lab.make_rig_dataset(tmp_path / "jittered", model=PENDULUM, seed=0)
    files = sorted(p.name for p in jittered.iterdir())
    assert len(files) == 10 and files == sorted(p.name for p in again.iterdir())
    for name in files:
        assert (again / name).read_bytes() == (jittered / name).read_bytes(), name
    assert rig_lab.truth_paths(again)[1].read_bytes() == rig_lab.truth_paths(jittered)[1].read_bytes()
    spec = load_spec(PENDULUM)
    assert rig_lab.true_plant(spec, seed=1)[1] != rig_lab.true_plant(spec, seed=0)[1]


def _half_cycle_peaks(q: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Largest |reading| between successive zero crossings of the true angle (the last, resting
    segment left out)."""
    edges = np.concatenate([[0], np.flatnonzero(np.diff(np.sign(q)) != 0) + 1, [len(q)]])
    return np.array([np.abs(y[a:b]).max() for a, b in itertools.pairwise(edges[:-1])])


def test_a_free_swing_of_the_true_elbow_loses_a_fixed_angle_per_half_cycle():
    """Dry friction's signature: amplitude falls by a constant step, not in proportion.

    A linear pendulum with viscous damping (e^-delta per half cycle) and a Coulomb torque F
    swings about an equilibrium shifted by F/k against the motion, so half-cycle peaks obey
    A' = e^-delta A - c with c = (1 + e^-delta) F / k (k = m g c of the link). The fit of (e^-delta,
    c) to the measured peaks from 0.6 rad: each peak reads within ~1 mrad (READING_SIGMA; its
    bias, the largest of a few noisy samples, is the same on every peak), which moves c by ~2 %
    over four steps; the pendulum's sin stiffness k (1 - A^2 / 8) is up to 4.5 % soft at 0.6 rad.
    Hence 10 %. Without the friction the same fit gives c ~ 0.
    """
    spec = load_spec(PENDULUM)
    perturbed, _ = rig_lab.true_plant(spec, seed=0)
    hidden = rig_lab.hidden_effects(perturbed, rig_lab.Rig.from_spec(spec))
    fits = {}
    for label, effects in (("true", hidden), ("viscous", rig_lab.Hidden({}, hidden.armature))):
        model = fix_joints(rig_lab.with_effects(perturbed, effects), {"shoulder": 0.0}).compile()
        t = rig_lab.timestamps_us(8.0, np.random.default_rng(0), regular=True)
        q = rig_lab.simulate(model, t, np.zeros((len(t), model.nu)), [0.6])[:, 0]
        peaks = _half_cycle_peaks(q, rig_lab.measure_angles(q, np.random.default_rng(1)))
        assert len(peaks) >= 4, label
        rows = np.column_stack([peaks[:-1], -np.ones(len(peaks) - 1)])
        fits[label] = (np.linalg.lstsq(rows, peaks[1:], rcond=None)[0], model, q)
    (decay, step), model, q = fits["true"]
    k, inertia = rig_lab.gravity_torques(model)[0], rig_lab.joint_inertias(model)[0]
    delta = model.dof_damping[0] / (2 * inertia) * math.pi / math.sqrt(k / inertia)
    friction = hidden.frictionloss["elbow"]
    assert step == pytest.approx((1 + math.exp(-delta)) * friction / k, rel=0.10)
    assert decay == pytest.approx(math.exp(-delta), rel=0.05)
    assert abs(q[-1]) <= friction / k  # stopped off the bottom, inside the stick band
    assert abs(fits["viscous"][0][1]) < 0.1 * step


def test_the_recorded_free_swings_stop_where_the_published_model_still_swings(jittered):
    """Each recorded free swing has come to rest in its last second: its spread there is the
    readings' own (READING_SIGMA; ~200 samples estimate a std within 5 %, so 1.25 READING_SIGMA
    is 5 standard errors), while the published model, viscous damping only, started from rest at
    the same angles still moves by more than 10 READING_SIGMA."""
    nominal = mujoco.MjModel.from_xml_path(str(PENDULUM))
    swings = [(e, table) for e, table in _runs(jittered) if e["kind"] == "free_swing"]
    starts = {r["name"]: r["start"] for r in _truth(jittered)["run"]}
    assert len(swings) == 3
    for entry, table in swings:
        last = table[:, 0] > table[-1, 0] - 1.0
        assert np.all(table[last, 3:].std(axis=0) < 1.25 * READING_SIGMA), entry["name"]
        t_us = np.round(table[:, 0] * 1e6).astype(np.int64)
        q = rig_lab.simulate(nominal, t_us, np.zeros((len(t_us), 2)), starts[entry["name"]])
        assert np.all(q[last].std(axis=0) > 10 * READING_SIGMA), entry["name"]


def test_compare_runs_on_the_regular_dataset_with_the_rigs_model(regular):
    result = subprocess.run(
        [sys.executable, "-m", "twin.cli", "compare", str(regular), "--model", str(PENDULUM), "--initial", "rest"],
        capture_output=True, text=True, cwd=Path(__file__).parent.parent, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    rows = [line.split() for line in result.stdout.splitlines() if line.startswith(("swing_", "chirp_"))]
    assert len(rows) == 12 and {r[3] for r in rows} == {"shoulder", "elbow"}


def test_rotpend_lab_with_a_torque_rig_model_writes_the_rig_lab_dataset(tmp_path, capsys):
    out = tmp_path / "lab"
    assert main(["lab", "--model", str(ACROBOT), "--out", str(out), "--regular-time", "--seed", "3"]) == 0
    assert "truth (do not give it to identification)" in capsys.readouterr().out
    dataset = load_dataset(out, model_spec=load_spec(ACROBOT))  # another rig's names and scale
    assert len(dataset.experiments) == 9
    assert dataset.experiments[0].inputs == ("tau_shoulder", "tau_elbow")
    assert _truth(out)["truth"]["seed"] == 3
    assert main(["lab", "--model", str(ACROBOT), "--out", str(out), "--effect", "dry_friction=0.01"]) == 2
    assert "--effect" in capsys.readouterr().err


@pytest.mark.slow
def test_improve_names_the_torque_rigs_frictions_and_rotor_inertia_under_its_published_priors(jittered, tmp_path):
    """The worked "your own rig" example end to end: the jittered logger's runs, the MAP
    identification of the published MJCF, then improve under the published values as priors.

    Dry friction on both joints and the elbow's rotor inertia are named; the elbow's friction and
    rotor inertia come back within 15 %. The shoulder also has a smooth friction law outside the
    library, tau = -F (2/pi) atan(qdot / v0): one Coulomb term stands for its frictionloss plus
    the share of F the run's speeds reach, so its size lies between the frictionloss alone and
    frictionloss + F (``coulomb_equivalent``), 15 % either side. That law leaves a residual no
    library effect explains, so the last decision is neither a missing effect nor the noise
    floor. The held-out error of the final model is below the identified model's (round by round
    it need not fall: each round's test is on the train runs, and with the atan law unexplained the
    armature's joint refit raised the median held-out residual from 15.0 to 17.7 noise variances
    while the test NRMSE from rest fell)."""
    from identification.diagnosis.improve import improve
    from identification.diagnosis.select import Reason
    from identification.rig_identify import identify_rig

    published = load_spec(PENDULUM)
    exps = list(load_dataset(jittered, model_spec=published).experiments)
    fitted = identify_rig(published, exps, quiet=True, tables=False).spec
    result = improve(fitted, exps, out=tmp_path / "rounds", reference=published, max_effects=4, quiet=True)
    found = {(n, j): v for n, j, v in result.effects}
    truth = _truth(jittered)
    hidden = {(e["name"], e["joint"]): e["value"] for e in truth["effect"]}
    assert {("dry_friction", "elbow"), ("dry_friction", "shoulder"), ("armature", "elbow")} <= set(found), [
        r.search.decision for r in result.rounds]
    for key in (("dry_friction", "elbow"), ("armature", "elbow")):
        assert found[key] == pytest.approx(hidden[key], rel=0.15), (key, found[key])
    low, high = hidden[("dry_friction", "shoulder")], truth["coulomb_equivalent"]["shoulder"]
    assert 0.85 * low <= found[("dry_friction", "shoulder")] <= 1.15 * high
    last = result.rounds[-1].search.decision.reason
    assert last in (Reason.PARAMETERS_IMPLAUSIBLE, Reason.UNEXPLAINED), result.rounds[-1].search.decision
    errors = [r.search.current.median_mse for r in result.rounds]
    assert len(errors) == 4 and errors[-1] < errors[0], errors
