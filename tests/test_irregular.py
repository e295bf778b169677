"""Irregular sample times: simulated at the recorded times, resampled on request, split at gaps."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from identification.compare import compare
from identification.dataset import load_dataset
from identification.experiments import Experiment, _predict_irregular, compile_for, predict
from identification.fitting import fit
from twin.errors import DatasetError
from twin.model import load_spec

ACROBOT = Path(__file__).parent / "data" / "acrobot2.xml"
INPUTS, OUTPUTS = ("tau_shoulder", "tau_elbow"), ("q_shoulder", "q_elbow")
Y0 = (0.3, -0.2)


def _torques(t: np.ndarray, scale: float = 1.0) -> np.ndarray:
    return scale * np.column_stack([0.05 * np.sin(3 * t), 0.02 * np.sin(5 * t + 1)])


def _jittered(n: int, seed: int = 0, h: float = 0.005, jitter: float = 0.002) -> np.ndarray:
    t = np.arange(n) * h + np.random.default_rng(seed).uniform(-jitter, jitter, n)
    t[0] = 0.0
    return t


def _acrobot(timestep: float | None = None) -> mujoco.MjSpec:
    spec = mujoco.MjSpec.from_file(str(ACROBOT))
    if timestep is not None:
        spec.option.timestep = timestep
    return spec


def _run(t: np.ndarray, u: np.ndarray, name: str = "j") -> Experiment:
    y = np.zeros((len(t), 2))
    y[0] = Y0
    return Experiment(name, "other", t, u, y, inputs=INPUTS, outputs=OUTPUTS)


def _reference(model: mujoco.MjModel, times: np.ndarray, u: np.ndarray, switch: np.ndarray, fine: float):
    """mj_step loop: u[k] applied exactly from switch[k] on, angles read exactly at ``times``; every
    interval between events is cut into equal steps of at most ``fine``."""
    data = mujoco.MjData(model)
    data.qpos[:] = Y0
    out = np.empty((len(times), 2))
    now, ti, si = 0.0, 0, 0
    for event in sorted(set(times.tolist()) | set(switch.tolist())):
        if event > now:
            m = int(np.ceil((event - now) / fine - 1e-9))
            model.opt.timestep = (event - now) / m
            for _ in range(m):
                mujoco.mj_step(model, data)
            now = event
        while si < len(switch) and switch[si] <= now:
            data.ctrl[:] = u[si]
            si += 1
        while ti < len(times) and times[ti] <= now:
            out[ti] = data.qpos
            ti += 1
    return out


def _linearization(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """M and K of the linearization about hanging down, M q'' = -K q, both from inverse dynamics at
    rest (M column j: the force for q'' = e_j; K: the slope of the gravity force)."""
    data = mujoco.MjData(model)

    def force(q: np.ndarray, qacc: np.ndarray) -> np.ndarray:
        data.qpos[:], data.qvel[:], data.qacc[:] = q, 0.0, qacc
        mujoco.mj_inverse(model, data)
        return data.qfrc_inverse.copy()

    zero, eye, eps = np.zeros(model.nv), np.eye(model.nv), 1e-6
    M = np.column_stack([force(zero, eye[j]) - force(zero, zero) for j in range(model.nv)])
    K = np.column_stack([(force(eps * eye[j], zero) - force(-eps * eye[j], zero)) / (2 * eps) for j in range(model.nv)])
    return M, K


def _fastest_mode(model: mujoco.MjModel) -> float:
    """Largest natural frequency (rad/s) of the linearization about hanging down."""
    M, K = _linearization(model)
    return float(np.sqrt(np.max(np.linalg.eigvals(np.linalg.solve(M, K)).real)))


@pytest.mark.parametrize("rig", ["acrobot2", "rotpend"])
def test_a_regular_grid_through_the_irregular_path_equals_the_fast_path(rig):
    t = np.arange(801) * 0.005
    if rig == "acrobot2":
        spec, exp = _acrobot(), _run(t, _torques(t, 20.0))
    else:  # the shipped rig: a filtered motor, link 1 free
        spec = load_spec()
        y = np.zeros((len(t), 2))
        y[0] = (-3.0, 0.2)
        exp = Experiment("r", "chirp", t, 0.3 * np.sin(2 * t * (1 + t))[:, None], y)
    assert exp.regular
    model = compile_for(spec, exp)
    fast = predict(model, [exp])[0]
    slow = _predict_irregular(model, [exp], [None], 1)[0]
    assert fast.shape == slow.shape == (len(t), 2)
    assert np.abs(fast - slow).max() < 1e-12
    assert np.ptp(fast[:, 0]) > 0.1  # the run moves


def test_the_fit_simulates_irregular_runs_as_predict_does():
    t = _jittered(600)
    exp = _run(t, _torques(t, 10.0))
    spec = _acrobot()
    assert not exp.regular
    want = predict(compile_for(spec, exp), [exp])[0]
    got = fit(spec, [exp], (), estimate_initial=False, uncertainties=False).predictions[0]
    assert got.shape == want.shape
    assert np.array_equal(got, want)


def test_a_jittered_run_matches_a_fine_reference_within_the_rk4_and_hold_bounds():
    """Against an mj_step loop at 1/16 of the timestep that holds inputs exactly and reads the
    angles exactly at the recorded times.

    - With the reference switching its inputs where the physics grid does (the quantized hold of
      identification.experiments.schedule), only integration and read-out differ: RK4's global
      error on a motion of amplitude A and fastest mode w over T is about A T w^5 dt^4 / 120 (the
      5th-order local error of each of T / dt steps), the Hermite read-out adds at most
      dt^4 / 384 A w^4; and the error must fall ~16x when dt halves (4th order; a linear
      read-out would fall 4x).
    - With the inputs switching exactly at the recorded times, the hold's quantization adds a
      delay in [0, dt) to every switch: to first order the error is that of delaying the smooth
      input, at most the error of delaying every switch by a whole dt; it halves with dt.
    """
    t = _jittered(1201)
    u = _torques(t)
    errors = {}
    for dt in (0.0025, 0.00125):
        model = compile_for(_acrobot(dt), _run(t, u))
        pred = predict(model, [_run(t, u)])[0]
        quantized = np.ceil(t / dt - 1e-6) * dt
        ref_q = _reference(compile_for(_acrobot(dt), _run(t, u)), t, u, quantized, dt / 16)
        ref_exact = _reference(compile_for(_acrobot(dt), _run(t, u)), t, u, t, dt / 16)
        ref_delayed = _reference(compile_for(_acrobot(dt), _run(t, u)), t, u, t + dt, dt / 16)
        errors[dt] = (np.abs(pred - ref_q).max(), np.abs(pred - ref_exact).max(),
                      np.abs(ref_delayed - ref_exact).max())  # fmt: skip
        if dt == 0.0025:
            w, amplitude, span = _fastest_mode(model), np.abs(ref_exact).max(), t[-1]
            bound = amplitude * span * w**5 * dt**4 / 120 + dt**4 / 384 * amplitude * w**4
            assert errors[dt][0] < bound
    (q1, e1, d1), (q2, e2, d2) = errors[0.0025], errors[0.00125]
    assert q1 / q2 > 8  # 4th order
    assert e1 < d1 and e2 < d2
    assert 1.5 < e1 / e2 < 3  # 1st order: the hold's quantization dominates


def _write_csv(path: Path, t: np.ndarray, u: np.ndarray, y: np.ndarray) -> None:
    rows = ["time_s,T1,T2,phi1,phi2"]
    rows.extend(",".join(repr(float(v)) for v in (ti, *ui, *yi)) for ti, ui, yi in zip(t, u, y, strict=True))
    path.write_text("\n".join(rows) + "\n")


def _manifest(folder: Path, dataset: str = "", experiment: str = "") -> None:
    (folder / "dataset.toml").write_text(
        f'[dataset]\nh = 0.005\n{dataset}[dataset.columns]\ntime = "time_s"\n'
        'inputs = { T1 = "tau_shoulder", T2 = "tau_elbow" }\noutputs = { phi1 = "q_shoulder", phi2 = "q_elbow" }\n'
        f'[[experiment]]\nname = "run"\nfile = "run.csv"\nkind = "other"\n{experiment}'
    )


def _recorded(tmp_path: Path, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u = _torques(t, 3.0)
    y = predict(compile_for(_acrobot(), _run(t, u)), [_run(t, u)])[0]
    _write_csv(tmp_path / "run.csv", t, u, y)
    return u, y


def test_measured_torques_at_jittered_times_just_work(tmp_path):
    t = _jittered(1000)
    _, y = _recorded(tmp_path, t)
    _manifest(tmp_path)
    spec = _acrobot()
    (exp,) = load_dataset(tmp_path, model_spec=spec).experiments
    assert not exp.regular and exp.h == 0.005 and exp.resampled_from is None  # h: the nominal period
    assert np.array_equal(exp.t, t) and np.array_equal(exp.y, y)
    comparison = compare(spec, [exp], initial="rest")
    assert comparison.mean_nrmse() < 1e-12
    assert any("recorded irregular times" in n and "run" in n for n in comparison.notes)


def test_resample_puts_the_run_on_a_regular_grid_and_says_so(tmp_path):
    t = _jittered(1000, jitter=0.0015)
    u, y = _recorded(tmp_path, t)
    _manifest(tmp_path, dataset="resample = 0.004\n")
    spec = _acrobot()
    (exp,) = load_dataset(tmp_path, model_spec=spec).experiments
    assert exp.regular and exp.h == pytest.approx(0.004)
    assert exp.resampled_from == pytest.approx(np.median(np.diff(t)))
    held = np.searchsorted(t, exp.t + 1e-12, side="right") - 1
    assert np.array_equal(exp.u, u[held])
    # truth at the grid times: the recorded run simulated with the grid times added as samples that
    # hold the same input (no new switch). On a smooth motion the spline errs by about
    # 5/384 s^4 max|q|, with q <= A w^4 for a motion of amplitude A and fastest mode w; the
    # held torque makes q'' jump by M^-1 du at each sample, which a spline (smooth in q'') misses by
    # about s^2 / 8 of the jump
    both = np.unique(np.concatenate([t, exp.t]))
    merged = _run(both, u[np.searchsorted(t, both + 1e-12, side="right") - 1])
    model = compile_for(spec, merged)
    truth = predict(model, [merged])[0][np.searchsorted(both, exp.t)]
    step, amplitude = np.diff(t).max(), np.abs(y).max()
    jump = np.linalg.norm(np.linalg.inv(_linearization(model)[0]), 2) * np.abs(np.diff(u, axis=0)).max()
    bound = 5 / 384 * step**4 * amplitude * _fastest_mode(model) ** 4 + step**2 / 8 * jump
    assert 0 < np.abs(exp.y - truth).max() < bound
    lines = compare(spec, [exp], initial="rest").notes
    assert len([n for n in lines if n.startswith("resampled onto a regular grid")]) == 1


def test_a_time_gap_splits_the_run_or_max_gap_keeps_it_whole(tmp_path):
    t = _jittered(800)
    t[400:] += 0.5  # 0.5 s of lost samples
    _recorded(tmp_path, t)
    _manifest(tmp_path)
    spec = _acrobot()
    pieces = load_dataset(tmp_path, model_spec=spec).experiments
    assert [e.name for e in pieces] == ["run.part1", "run.part2"]
    assert [e.segment for e in pieces] == [(1, 2), (2, 2)] and {e.split for e in pieces} == {"train"}
    assert len(pieces[0].t) == 400 and pieces[1].t[0] == t[400]
    notes = compare(spec, list(pieces), initial="rest").notes
    assert any("split at time gaps" in n and "run x2" in n for n in notes)
    _manifest(tmp_path, experiment="max_gap = 1.0\n")
    (whole,) = load_dataset(tmp_path, model_spec=spec).experiments
    assert whole.name == "run" and len(whole.t) == 800


def test_a_gap_leaving_too_few_samples_is_one_line_naming_the_row(tmp_path):
    t = _jittered(100)
    t[98:] += 1.0
    _recorded(tmp_path, t)
    _manifest(tmp_path)
    with pytest.raises(DatasetError, match="max_gap") as info:
        load_dataset(tmp_path, model_spec=_acrobot())
    assert "run.csv:100" in str(info.value) and "\n" not in str(info.value)
