"""Staged identification: recovery and noise floor on the default virtual lab (slow), CLI end to end
on a short synthetic dataset, CLI errors.

The slow tests run on identification.lab's dataset (seed 0, no hidden effect), compared with the
truth written beside it. The synthetic plant of the fast end-to-end test is the twin with its combinations moved 10-30 % off the shipped ones (km, the
reference that fixes the one common scale the angles cannot tell, stays), sensed as the rig senses:
Gaussian noise of 1 mV on a 0.78 V/rad sensor (1.28e-3 rad) and a 12-bit ADC over 4.9 V
(1.54e-3 rad per count). Experiments follow the seed: free swings of link 2 with link 1 held down,
motor steps with link 2 held, unconstrained chirp / sine / waveform runs, 2/3 train, 1/3 test.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from identification.dataset import load_dataset
from identification.experiments import Experiment, compile_for, predict
from identification.fitting import read_start, write_identifiable
from identification.lab import make_lab_dataset, truth_paths
from identification.staged import identify, start_parameters
from twin.cli import main
from twin.model import load_spec
from twin.sensors import sensor_chain_from_model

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


def _joint_rss(result, runs, joint: str) -> float:
    """Sum of squared residuals (rad^2) of ``joint`` over the runs of the last stage of ``result``."""
    fit = result.stages[-1].fit
    total = 0.0
    for e, y in zip(runs, fit.predictions, strict=True):
        c = e.outputs.index(joint)
        total += float(np.sum((e.y[:, c] - y[:, c]) ** 2))
    return total


def test_identify_weighs_each_joints_residuals_as_asked():
    """``weights`` reach every fit: the same weight on both joints changes no fitted value beyond
    rounding (the damping and the stopping tests are relative), and a weight 30x larger on theta1
    makes the polish trade theta2's error for theta1's."""
    tspec, _ = truth_spec()
    exps, _ = synthetic_experiments(tspec, scale=0.5, seed=3)
    runs = [e for e in exps if e.split == "train" and not e.fixed][:3]
    start = tspec.copy()
    ident, prior = read_start(start)
    write_identifiable(start, replace(ident, P1=ident.P1 * 1.1, b1=ident.b1 * 0.9, g1=ident.g1 * 1.05), prior)
    options = {"initialize": False, "groups": ("polish",), "mirror": False, "tables": False, "max_nfev": 4,
               "quiet": True, "stage_intervals": False, "fresh_intervals": False}
    plain = identify(start, runs, **options)
    uniform = identify(start, runs, weights={"theta1": 1 / NOISE_RAD, "theta2": 1 / NOISE_RAD}, **options)
    for name, value in plain.identifiable.as_dict().items():
        assert getattr(uniform.identifiable, name) == pytest.approx(value, rel=1e-6), name
    tilted = identify(start, runs, weights={"theta1": 30 / NOISE_RAD, "theta2": 1 / NOISE_RAD}, **options)
    assert _joint_rss(tilted, runs, "theta1") < _joint_rss(plain, runs, "theta1")
    assert _joint_rss(tilted, runs, "theta2") > _joint_rss(plain, runs, "theta2")
    # the default weighs by the noise floors: alike sensors (these runs') are the fit in rad, bit for bit;
    # a theta2 sensor five times noisier weighs about 0.2 of theta1 (1 / sqrt(26) with the quantization
    # in both floors; the median absolute deviation of quantized third differences is coarse)
    from identification.diagnosis.noise import noise_floor, relative_weights

    assert identify(start, runs, weights={}, **options).identifiable == plain.identifiable
    rng = np.random.default_rng(5)
    noisy = [replace(e, y=e.y + np.outer(rng.normal(0.0, 5 * NOISE_RAD, len(e.t)), [0.0, 1.0])) for e in runs]
    w = relative_weights(noise_floor(noisy))
    assert w["theta1"] == 1.0 and 0.15 < w["theta2"] < 0.3
    by_noise = identify(start, noisy, **options)
    assert by_noise.identifiable == identify(start, noisy, weights=w, **options).identifiable
    assert by_noise.identifiable != identify(start, noisy, weights={}, **options).identifiable


@pytest.fixture(scope="module")
def virtual_lab(tmp_path_factory):
    """The default virtual lab (seed 0, no hidden effect): its experiments and its truth's combinations.

    The truth file is read by the test only; identification never sees it.
    """
    out = make_lab_dataset(tmp_path_factory.mktemp("lab") / "data", seed=0)
    truth = tomllib.loads(truth_paths(out)[0].read_text())["identifiable"]
    return list(load_dataset(out).experiments), truth


@pytest.fixture(scope="module")
def fitted(virtual_lab):
    exps, _ = virtual_lab
    return identify(load_spec(), exps, quiet=True)


def _scale_free(values: dict[str, float]) -> dict[str, float]:
    """X/km for the terms the one common scale multiplies (P, g, b), tau_e as it is."""
    return {n: (v if n == "tau_e" else v / values["km"]) for n, v in values.items() if n != "km"}


@pytest.mark.slow
def test_recovers_the_identifiable_combinations_within_2_percent(virtual_lab, fitted):
    """The angles fix P1, P2, P3, g1, g2, b1, b2 only relative to km (torque is never measured), and
    the lab moves km too: the eight scale-free ratios X/km and tau_e are compared with the truth's.

    2 % is twice the widest 95 % interval of the fit (P1, +-1 %; link 2's common scale +-0.8 %):
    the interval itself is checked to be that narrow, so the test fails on a design that cannot
    tell the combinations apart, not only on an unlucky noise draw.
    """
    _, truth = virtual_lab
    got, want = _scale_free(fitted.identifiable.as_dict()), _scale_free(truth)
    polish = fitted.stages[-1].fit
    km = fitted.identifiable.km
    assert set(want) == {"P1", "P2", "P3", "g1", "g2", "b1", "b2", "tau_e"}
    for name, value in want.items():
        assert got[name] == pytest.approx(value, rel=0.02), name
        lo, hi = polish.intervals[name]
        half = 0.5 * (hi - lo) / (1.0 if name == "tau_e" else km)
        assert half < 0.01 * got[name], (name, half / got[name])


@pytest.mark.slow
def test_test_runs_reach_the_noise_floor(virtual_lab, fitted):
    """Floor: sensor noise and ADC quantization, sigma = sqrt(noise^2 + lsb^2 / 12) / gamma1 rad
    (1 mV noise dithers the 1.2 mV ADC step, so the two add as independent errors), i.e. NRMSE
    sigma sqrt(N) / ||y - mean(y)|| per run and signal.

    A model at the optimum leaves only that noise; 10 % above it allows a model error of
    0.46 sigma RMS and the run's own noise fluctuation (the RMS of N ~ 800 samples varies by
    1/sqrt(2N) ~ 2.5 %, so 10 % is four of those). Estimating 4 initial values per run lowers the
    residual by only 4/N.
    """
    exps, _ = virtual_lab
    model = load_spec().compile()
    sigma = {}
    for joint in ("theta1", "theta2"):
        chain = sensor_chain_from_model(model, joint)
        sigma[joint] = math.hypot(chain.noise, chain.lsb / math.sqrt(12)) / chain.gamma1
    by_name = {e.name: e for e in exps}
    rows = [r for t in fitted.tables for r in t.rows if r.split == "test"]
    assert len(rows) >= 8
    for r in rows:
        e = by_name[r.experiment]
        y = e.y[:, e.outputs.index(r.signal)]
        floor = sigma[r.signal] * math.sqrt(len(y)) / np.linalg.norm(y - y.mean())
        assert r.nrmse <= 1.1 * floor, (r, floor)


@pytest.mark.slow
def test_table9_start_reaches_the_same_optimum(virtual_lab, fitted):
    exps, _ = virtual_lab
    spec = load_spec()
    other = identify(spec, exps, start=start_parameters("table9", spec), quiet=True)
    a, b = fitted.identifiable.as_dict(), other.identifiable.as_dict()
    assert list(a) == list(b) and len(a) == 9  # the nine identifiable combinations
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


def test_an_interrupted_identify_says_so_in_the_model_and_prints_no_nan(tmp_path, capsys, monkeypatch):
    """Ctrl-C after the second iteration of stage 1: the written MJCF's header names the stage and
    the iteration, and the intervals that were not computed say so instead of printing nan."""
    from identification.dataset import write_dataset
    from twin.progress import Progress

    tspec, _ = truth_spec()
    exps, _ = synthetic_experiments(tspec, scale=0.25, seed=1)
    write_dataset(tmp_path / "data", [e for e in exps if e.kind == "free_swing"])
    update = Progress.update

    def ctrl_c_after_two(self, n=1, status=""):
        update(self, n, status)
        if self.count == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(Progress, "update", ctrl_c_after_two)
    out = tmp_path / "fitted.xml"
    assert main(["identify", str(tmp_path / "data"), "--out", str(out), "--quiet"]) == 130
    captured = capsys.readouterr()
    assert "nan" not in captured.out.lower()
    assert "95% not computed (fit interrupted)" in captured.out
    header = out.read_text().split("-->")[0]
    assert "INTERRUPTED (Ctrl-C) in stage 1 link 2: free swings" in header
    assert "after iteration 2 of at most" in header
    assert "not a finished identification" in header
    load_spec(out)  # the best model so far still loads
