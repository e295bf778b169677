"""Staged identification on synthetic lab data with no hidden effect: recovery, noise floor, CLI errors.

The synthetic plant is the twin with its combinations moved 10-30 % off the shipped ones (km, the
reference that fixes the one common scale the angles cannot tell, stays), sensed as the rig senses:
Gaussian noise of 1 mV on a 0.78 V/rad sensor (1.28e-3 rad) and a 12-bit ADC over 4.9 V
(1.54e-3 rad per count). Experiments follow the seed: free swings of link 2 with link 1 held down,
motor steps with link 2 held, unconstrained chirp / sine / waveform runs, 2/3 train, 1/3 test.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from identification.experiments import Experiment, compile_for, predict
from identification.fitting import read_start, write_identifiable
from identification.staged import identify, start_parameters
from twin.cli import main
from twin.model import load_spec

NOISE_RAD = 1e-3 / 0.779859  # sensor_noise V / gamma1 V/rad (model/rotpend.xml)
COUNT_RAD = 4.9 / 2**12 / 0.779859  # one ADC count in rad
H = 0.005
FACTORS = {"P1": 1.15, "P2": 0.85, "P3": 0.9, "g1": 1.3, "g2": 0.88, "b1": 1.1, "b2": 2.0, "tau_e": 1.25}


def truth_spec():
    spec = load_spec()
    ident, prior = read_start(spec)
    truth = replace(ident, **{k: getattr(ident, k) * f for k, f in FACTORS.items()})
    tspec = spec.copy()
    write_identifiable(tspec, truth, prior)
    return tspec, truth


def _sense(y: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return np.round((y + rng.normal(0.0, NOISE_RAD, y.shape)) / COUNT_RAD) * COUNT_RAD


def synthetic_experiments(tspec, *, seed: int = 0, scale: float = 1.0) -> tuple[list[Experiment], list[np.ndarray]]:
    """Seed-like runs on the true plant: (noisy experiments, noiseless truths). ``scale`` stretches durations."""
    rng = np.random.default_rng(seed)
    runs = []

    def t_of(seconds: float) -> np.ndarray:
        return np.arange(round(seconds * scale / H)) * H

    for k, a in enumerate([math.pi / 4, -3 * math.pi / 4, -5 * math.pi / 6, 10 * math.pi / 12, 3 * math.pi / 4, math.pi / 4]):
        t = t_of(6.0)
        runs.append(("free_swing", f"swing_{k}", t, np.zeros(len(t)), {"theta1": -math.pi}, (-math.pi, a)))
    for k, amp in enumerate([0.3, -0.5, 0.4]):
        t = t_of(3.0)
        u = np.where((t > 0.5) & (t < 1.5), amp, np.where(t >= 1.5, -0.5 * amp, 0.0))
        runs.append(("step", f"step_{k}", t, u, {"theta2": 0.0}, (-math.pi, 0.0)))
    t = t_of(8.0)
    runs.append(("chirp", "chirp_0", t, 0.15 * np.sin(2 * math.pi * (0.2 + 0.25 * t) * t), {}, (-math.pi, 0.0)))
    runs.append(("sine", "sine_0", t, 0.2 * np.sin(2 * math.pi * 1.7 * t), {}, (-math.pi, 0.0)))
    runs.append(("waveform", "waveform_0", t, 0.2 * np.sign(np.sin(2 * math.pi * 0.6 * t)), {}, (-math.pi, 0.0)))
    prbs = np.repeat(rng.choice([-0.4, 0.4], size=len(t) // 4 + 1), 4)[: len(t)]  # 20 ms bits: excites J/b1, tau_e
    runs.append(("waveform", "prbs_0", t, prbs, {}, (-math.pi, 0.0)))
    runs.append(("chirp", "chirp_1", t, 0.12 * np.sin(2 * math.pi * (0.3 + 0.2 * t) * t), {}, (-math.pi, 0.0)))
    test_names = {"swing_5", "swing_2", "step_2", "chirp_1"}
    exps, truths = [], []
    for kind, name, t, u, fixed, (a1, a2) in runs:
        y0 = np.column_stack([np.full(len(t), a1), np.full(len(t), a2)])
        e = Experiment(name=name, kind=kind, t=t, u=u[:, None], y=y0, fixed=fixed,
                       split="test" if name in test_names else "train")  # fmt: skip
        init = {j: (v, 0.0) for j, v in (("theta1", a1), ("theta2", a2)) if j not in fixed}
        y = predict(compile_for(tspec, e), [e], initial=[init])[0]
        noisy = y.copy()
        for c, j in enumerate(e.outputs):
            if j not in fixed:
                noisy[:, c] = _sense(y[:, c], rng)
        exps.append(replace(e, y=noisy))
        truths.append(y)
    return exps, truths


@pytest.fixture(scope="module")
def lab():
    tspec, truth = truth_spec()
    exps, truths = synthetic_experiments(tspec)
    return exps, truths, truth


def test_end_to_end_identify_cli_on_a_short_dataset(tmp_path, capsys):
    """Real end-to-end run (no polish, half-length runs): the swing ratios and b1 come out within 2 %."""
    from identification.dataset import write_dataset

    tspec, truth = truth_spec()
    exps, _ = synthetic_experiments(tspec, scale=0.5, seed=3)
    exps = [e for e in exps if e.name != "prbs_0"]
    write_dataset(tmp_path / "data", exps)
    out = tmp_path / "fitted.xml"
    assert main(["identify", str(tmp_path / "data"), "--out", str(out), "--no-polish", "--json"]) == 0
    import json

    result = json.loads(capsys.readouterr().out)
    got = result["identifiable"]
    assert got["g2"] / got["P2"] == pytest.approx(truth.g2 / truth.P2, rel=0.02)
    assert got["b2"] / got["P2"] == pytest.approx(truth.b2 / truth.P2, rel=0.02)
    assert got["b1"] == pytest.approx(truth.b1, rel=0.02)
    assert got["km"] == pytest.approx(truth.km)
    text = out.read_text()
    assert "identified by rotpend identify from" in text
    fitted = load_spec(out)
    assert fitted.joint("theta1").damping[0] == pytest.approx(got["b1"], rel=1e-5)


@pytest.fixture(scope="module")
def fitted(lab):
    exps, _, _ = lab
    spec = load_spec()
    return identify(spec, exps, quiet=True)


@pytest.mark.slow
def test_recovers_the_nine_combinations_within_2_percent(lab, fitted):
    _, _, truth = lab
    got = fitted.identifiable.as_dict()
    for name, value in truth.as_dict().items():
        assert got[name] == pytest.approx(value, rel=0.02), name


@pytest.mark.slow
def test_test_runs_reach_the_noise_floor(lab, fitted):
    """Floor: the NRMSE of the noiseless truth itself against the noisy readings (noise + ADC).

    A model at the optimum can only approach it; 10 % above it allows for the parameter and
    initial-state estimation error (a few parts in 1e3 on ~1e4 samples per run).
    """
    exps, truths, _ = lab
    floors = {}
    for e, y in zip(exps, truths, strict=True):
        for j in e.free_outputs:
            c = e.outputs.index(j)
            floors[(e.name, j)] = np.linalg.norm(e.y[:, c] - y[:, c]) / np.linalg.norm(e.y[:, c] - e.y[:, c].mean())
    rows = [r for t in fitted.tables for r in t.rows if r.split == "test"]
    assert rows
    for r in rows:
        assert r.nrmse <= 1.1 * floors[(r.experiment, r.signal)] + 1e-4, (r, floors[(r.experiment, r.signal)])


@pytest.mark.slow
def test_table9_start_reaches_the_same_optimum(lab, fitted):
    exps, _, _ = lab
    spec = load_spec()
    other = identify(spec, exps, start=start_parameters("table9", spec), quiet=True)
    a, b = fitted.identifiable.as_dict(), other.identifiable.as_dict()
    for name in a:
        assert b[name] == pytest.approx(a[name], rel=2e-3), name


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["identify", "{tmp}/nothing", "--out", "{tmp}/f.xml"], "dataset.toml"),
        (["identify", "{tmp}/nothing", "--out", "{tmp}/f.xml", "--start", "table7"], "--start"),
        (["identify", "{tmp}/nothing", "--out", "{tmp}/f.txt"], "--out"),
        (["identify", "{tmp}/nothing", "--out", "{tmp}/f.xml", "--model", "{tmp}/no.xml"], "no.xml"),
        (["identify", "{tmp}/nothing", "--out", "{tmp}/f.xml", "--max-iterations", "0"], "--max-iterations"),
    ],
)
def test_cli_bad_input_is_a_one_line_error(tmp_path, capsys, argv, needle):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err, err
    assert not (tmp_path / "f.xml").exists()
