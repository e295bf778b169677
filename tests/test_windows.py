"""Multiple-shooting windows: a window with its history continues the whole run; cutting; fits.

identification.diagnosis.windows cuts runs into windows; identification.experiments.prime_actuators
starts a window's motor filter and delay buffer where the commands before it leave them.
"""

from __future__ import annotations

import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest
from mujoco import rollout

from identification.compare import estimated_predictions
from identification.dataset import load_dataset
from identification.diagnosis import shooting_windows
from identification.diagnosis.windows import cut_runs, diagnosis_windows, undriven_runs
from identification.experiments import Experiment, addresses, compile_for, predict, schedule, step_controls
from identification.fitting import fit
from identification.lab import DOWN_DOWN, make_lab_dataset, truth_paths
from twin import signals
from twin.effects import add_effect
from twin.errors import DatasetError, OptionError
from twin.model import load_spec
from twin.rig import rig_of
from twin.sensors import measure, sensor_chain_from_model

_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS


def _driven(t: np.ndarray, u: np.ndarray, name: str = "chirp_01", kind: str = "chirp") -> Experiment:
    """A driven run of the lab's plan (both joints free, from rest hanging down) with placeholder
    readings: its first row is the start."""
    return Experiment(name, kind, t, u[:, None], np.tile(DOWN_DOWN, (len(t), 1)), source=f"{name}.csv")


def _lab_chirp() -> Experiment:
    t = signals.time_grid(4.0)
    return _driven(t, signals.chirp(t, amplitude=0.15, f0=0.2, f1=3.0))  # the lab's chirp_01


def _true_states(model: mujoco.MjModel, exp: Experiment) -> np.ndarray:
    """Full-physics states (N, nstate) of a run whose sample times lie on the physics grid, at its
    samples, by mujoco.rollout from rest at its first row with the held commands of
    identification.experiments.schedule: the joints' angles and velocities a window starts from."""
    data = mujoco.MjData(model)
    data.qpos[:] = exp.y[0]
    start = np.empty(mujoco.mj_stateSize(model, _STATE))
    mujoco.mj_getState(model, data, start, _STATE)
    sched = schedule(exp.t, model.opt.timestep)
    assert np.all(sched.frac == 0.0)
    ctrl = step_controls(model, exp, addresses(model, exp), sched, sched.nstep)
    states, _ = rollout.rollout(model, data, start[None], ctrl[None])
    return np.vstack([start[None], states[0]])[sched.left]


def _window_starts(model: mujoco.MjModel, run: Experiment, windows, states: np.ndarray) -> list[dict]:
    """{joint: (angle, velocity)} of the whole run at each window's first sample."""
    out = []
    for w in windows:
        k = int(np.searchsorted(run.t, w.t[0]))
        out.append({j: (float(states[k, 1 + model.jnt_qposadr[i]]), float(states[k, 1 + model.nq + model.jnt_dofadr[i]]))
                    for i, j in ((mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j), j) for j in run.outputs)})  # fmt: skip
    return out


def _worst(run: Experiment, whole: np.ndarray, windows, preds) -> float:
    """Largest |window prediction - whole-run prediction| (rad) over the windows' samples."""
    errs = []
    for w, p in zip(windows, preds, strict=True):
        k = int(np.searchsorted(run.t, w.t[0]))
        errs.append(float(np.abs(p - whole[k : k + len(w.t)]).max()))
    return max(errs)


WINDOW_TOL = 1e-6
"""rad. A window started from the whole run's own joint state, with its history, differs from the
whole run only in the motor's filter state: exact (prime_actuators) where the run has RK4's.
RK4's error on x' = (u - x) / tau is (dt / tau)^5 / 120 of |x - u| <= tau |u'| per step, summed over
the filter's memory of tau / dt steps: (dt / tau)^4 / 120 tau |u'|, with dt / tau = 0.25, tau =
10 ms and |u'| <= 2 pi 3 Hz 0.15 = 2.8 /s for the chirp: 1e-6. (The delay buffer's samples are the
run's own: with the delay a whole number of timesteps its linear interpolation is the same in
both.) That torque error km dx, decaying within tau, moves link 1, damped by b1, by km dx tau / b1
= 39.3 1e-6 0.01 / 5.3 = 7e-8 rad, and link 2 by as much again; the twin's Lyapunov exponent on
the lab's driven runs is ~0 (scripts/lyapunov.py). 1e-6 rad leaves a factor 7 and lies 1000x
below the sensor noise (~1.4e-3 rad)."""


def _delayed_twin() -> mujoco.MjSpec:
    """The shipped model with a 20 ms delay (8 timesteps) and a dead band on its filtered motor."""
    spec = load_spec()
    (motor,) = rig_of(spec).actuator_names
    add_effect(spec, "delay", 0.02, joint=motor)
    add_effect(spec, "deadband", 0.03, joint=motor)
    return spec


def _check_continuation(spec: mujoco.MjSpec, run: Experiment, count: int) -> None:
    """Windows started from the whole run's joint states: with their history within WINDOW_TOL of
    the whole run (through predict and through fit), without it (the motor's filter and delay
    buffer from rest) off by more than the sensor noise."""
    model = compile_for(spec, run)
    states = _true_states(model, run)
    whole = predict(model, [run])[0]
    assert np.abs(whole - states[:, 1:3]).max() == 0.0  # predict is that rollout
    windows = shooting_windows([run])
    assert len(windows) == count and all(w.history is not None for w in windows[1:])
    starts = _window_starts(model, run, windows, states)
    via_predict = predict(model, windows, initial=starts)
    via_fit = fit(spec, windows, [], estimate_initial=False, initial=starts, uncertainties=False).predictions
    assert _worst(run, whole, windows, via_predict) < WINDOW_TOL
    assert _worst(run, whole, windows, via_fit) < WINDOW_TOL
    bare = [replace(w, history=None) for w in windows]
    assert _worst(run, whole, bare, predict(model, bare, initial=starts)) > 1e-3


def test_a_window_with_its_history_continues_the_whole_run_with_delay_deadband_and_filter():
    spec = _delayed_twin()
    model = spec.compile()
    assert model.actuator_history[0, 0] > 0 and model.actuator_delay[0] == pytest.approx(0.02)
    assert int(model.actuator_dyntype[0]) == int(mujoco.mjtDyn.mjDYN_FILTER)
    run = _lab_chirp()
    assert run.regular
    _check_continuation(spec, run, 8)


def test_windows_cover_every_sample_once_in_order_and_closed_loop_records_stay_whole():
    t = signals.time_grid(4.0)  # 801 samples, 5 ms
    driven = _driven(t, signals.sine(t, amplitude=0.1, frequency=1.0), "sine_01", "sine")
    swing = Experiment("swing_01", "free_swing", t, np.zeros((len(t), 1)), np.tile([-math.pi, 0.8], (len(t), 1)),
                       fixed={"theta1": -math.pi})  # fmt: skip
    short = _driven(t[:121], signals.sine(t[:121], amplitude=0.1), "short", "sine")  # 0.6 s < 1.5 windows
    closed = replace(driven, name="closed_loop_01", kind="closed_loop", controller={"name": "lqr"})
    out = shooting_windows([swing, driven, short, closed])
    assert len(out) == 8 + 8 + 1 + 1
    assert out[-2] is short and out[-1] is closed
    assert [w.name for w in out[:8]] == [f"swing_01@{0.5 * k:.2f}s" for k in range(8)]
    windows = out[8:16]
    assert [w.name for w in windows] == [f"sine_01@{0.5 * k:.2f}s" for k in range(8)]
    assert np.array_equal(np.concatenate([w.t for w in windows]), driven.t)
    assert np.array_equal(np.concatenate([w.u for w in windows]), driven.u)
    assert np.array_equal(np.concatenate([w.y for w in windows]), driven.y)
    assert [len(w.t) for w in windows] == [100] * 7 + [101]  # the one sample left joins the last
    assert windows[0].history is None  # the run's own start, from rest
    for w in windows[1:]:
        times, commands = w.history
        k = int(np.searchsorted(driven.t, w.t[0]))
        assert np.array_equal(times, driven.t[:k]) and np.array_equal(commands, driven.u[:k])
        assert (w.kind, w.split, w.inputs, w.outputs, dict(w.fixed)) == (
            driven.kind, driven.split, driven.inputs, driven.outputs, dict(driven.fixed))  # fmt: skip
        assert "sine_01.csv" in w.source and f"{w.t[0]:.2f}" in w.source
    assert len(shooting_windows([driven], seconds=0.7)) == 6  # 4.005 s / 0.7 s = 5.7: 6 windows
    assert len(shooting_windows([driven], seconds=0.9)) == 4  # 4.45: the 0.4 s left joins the last
    (whole,) = shooting_windows([driven], seconds=10.0)
    assert whole is driven
    with pytest.raises(OptionError):
        shooting_windows([driven], seconds=0.0)


def test_diagnosis_cuts_the_undriven_runs_and_the_chaotic_ones_but_not_the_regular_driven_ones():
    """A free swing (link 1 held: no actuator left) loses no state in windows and is cut, also on a
    model with a backlash on the held joint; a gentle sine from rest (lambda ~0) stays whole."""
    t = signals.time_grid(4.0)
    driven = _driven(t, signals.sine(t, amplitude=0.1, frequency=1.0), "sine_01", "sine")
    swing = Experiment("swing_01", "free_swing", t, np.zeros((len(t), 1)), np.tile([-math.pi, 0.8], (len(t), 1)),
                       fixed={"theta1": -math.pi})  # fmt: skip
    spec = load_spec()
    assert [e.name for e in undriven_runs(spec, [swing, driven])] == ["swing_01"]
    assert [e.name for e in cut_runs(spec, [swing, driven])] == ["swing_01"]
    names = [w.name for w in diagnosis_windows(spec, [swing, driven])]
    assert names == [f"swing_01@{0.5 * k:.2f}s" for k in range(8)] + ["sine_01"]
    played = spec.copy()
    add_effect(played, "backlash", 0.03, joint="theta1")
    assert [e.name for e in undriven_runs(played, [swing, driven])] == ["swing_01"]


def test_a_batch_of_runs_of_different_lengths_simulates_each_alone_without_padding():
    """The whole run and its eight windows in one fit: every prediction bitwise that of the run
    simulated alone, and the steps counted only the runs' own (801 - 1 + 8 * (100 - 1) + 1 = 1593
    samples of 2 steps), none spent on padding the windows to the run's length."""
    spec = _delayed_twin()
    run = _lab_chirp()
    runs = [run, *shooting_windows([run])]
    starts = [{"theta1": (0.0, 0.0), "theta2": (0.0, 0.0)}] * len(runs)
    together = fit(spec, runs, [], estimate_initial=False, initial=starts, uncertainties=False, nthread=2)
    alone = [fit(spec, [r], [], estimate_initial=False, initial=[s], uncertainties=False, nthread=1).predictions[0]
             for r, s in zip(runs, starts, strict=True)]  # fmt: skip
    for got, want in zip(together.predictions, alone, strict=True):
        assert np.array_equal(got, want)
    nsub = round(run.h / spec.option.timestep)
    assert together.nfev == 1 and together.steps == nsub * sum(len(r.t) - 1 for r in runs)


def test_a_history_is_validated_like_the_other_fields():
    t = signals.time_grid(0.1)
    run = _driven(t, np.zeros(len(t)))
    before = np.array([-0.01, -0.005])
    Experiment(**{**_fields(run), "history": (before, np.zeros((2, 1)))})
    bad = [(before, np.zeros((2, 2))), (before[::-1], np.zeros((2, 1))), (np.array([-0.01, 0.0]), np.zeros((2, 1))),
           (before, np.array([[0.0], [np.nan]])), (np.array([]), np.zeros((0, 1))), (before,)]  # fmt: skip
    for history in bad:
        with pytest.raises(DatasetError):
            Experiment(**{**_fields(run), "history": history})


def _fields(exp: Experiment) -> dict:
    return {k: getattr(exp, k) for k in ("name", "kind", "t", "u", "y")}


def _read(model: mujoco.MjModel, exp: Experiment, y_true: np.ndarray, rng: np.random.Generator) -> Experiment:
    """``exp`` with the lab's reading of the true angles: the MJCF's sensor chain (noise, ADC)."""
    y = np.empty_like(y_true)
    for col, joint in enumerate(exp.outputs):
        chain = replace(sensor_chain_from_model(model, joint), deadzone=None)
        y[:, col] = measure(chain, y_true[:, col], rng=rng, initial=y_true[0, col], calibration=(chain.gamma0, chain.gamma1))
    return replace(exp, y=y)


def _noise_sd(model: mujoco.MjModel, joint: str) -> float:
    """The sensor's own noise (rad): voltage noise and the ADC's lsb^2 / 12, over the gain gamma1."""
    chain = sensor_chain_from_model(model, joint)
    return math.hypot(chain.noise, chain.lsb / math.sqrt(12)) / abs(chain.gamma1)


def _in_noise(model: mujoco.MjModel, exps, preds) -> np.ndarray:
    """Per run: mean over its free signals of the mean squared residual over the noise variance."""
    return np.array([np.mean([np.mean((e.y[:, e.outputs.index(j)] - p[:, e.outputs.index(j)]) ** 2)
                              / _noise_sd(model, j) ** 2 for j in e.free_outputs])
                     for e, p in zip(exps, preds, strict=True)])  # fmt: skip


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    out = make_lab_dataset(tmp_path_factory.mktemp("windows") / "lab", effects={}, seed=0)
    return list(load_dataset(out).experiments), load_spec(truth_paths(out)[1])


def test_windows_fitted_at_the_true_plant_score_the_noise_where_a_swing_up_run_does_not(lab):
    """Clean lab data, the true plant: fitting each window's start (4 numbers for 200 readings)
    leaves the sensor noise, MSE / sigma^2 = 1 - 4 / 200 (sigma from the MJCF's sensor chain, the
    sampling error of the mean of ~1600 squares a run is 4 %). On the lab's driven runs the twin is
    not chaotic (link 2 never passes over the top) and the whole runs from their fitted starts score
    the same. A swing-up (a resonant sine that takes link 2 over the top: chaotic) read by the same
    sensors is where windows matter: from any start fitted to 8 s of it the whole run drifts off by
    the growth of its noise-sized start error, orders of magnitude above the noise."""
    exps, truth = lab
    driven = [e for e in exps if e.name in ("chirp_01", "sine_02", "sine_ramp_01", "waveform_04")]
    assert len(driven) == 4
    t = signals.time_grid(8.0)
    swing_up = _driven(t, signals.sine(t, amplitude=0.5, frequency=1.4), "swing_up", "sine")
    model = compile_for(truth, swing_up)
    y_true = predict(model, [swing_up])[0]
    assert np.abs(y_true[:, 1] - y_true[0, 1]).max() > math.pi  # over the top
    swing_up = _read(model, swing_up, y_true, np.random.default_rng(1))
    runs = [*driven, swing_up]
    windows = shooting_windows(runs)
    assert len(windows) == 4 * 8 + 16
    res = fit(truth, windows, [], estimate_initial=True, estimate_initial_angles=True, max_nfev=5, uncertainties=False)
    per_window = _in_noise(model, windows, res.predictions)
    assert per_window.shape == (len(windows),)
    assert 0.85 < float(np.mean(per_window)) < 1.1
    assert np.all(per_window < 1.6)  # 200 squares: sd of one window's mean ~ 0.1
    whole = _in_noise(model, runs, estimated_predictions(truth, runs))
    assert whole.shape == (5,)
    assert np.all((whole[:4] > 0.8) & (whole[:4] < 1.15))
    assert whole[4] > 100 * float(np.mean(per_window[-16:]))


def _irregular_chirp(t: np.ndarray) -> Experiment:
    run = _driven(t, signals.chirp(t, amplitude=0.15, f0=0.2, f1=3.0))
    assert not run.regular
    return run


def test_an_irregular_run_is_cut_at_its_sample_times_with_its_recorded_times_as_history():
    rng = np.random.default_rng(0)
    t = np.arange(1001) * 0.005 + rng.uniform(-0.002, 0.002, 1001)
    t[0] = 0.0
    run = _irregular_chirp(t)
    windows = shooting_windows([run])
    assert len(windows) == 10
    assert np.array_equal(np.concatenate([w.t for w in windows]), t)
    for k, w in enumerate(windows):
        first = int(np.searchsorted(t, w.t[0]))
        assert not w.regular and w.h == run.h  # the run's nominal period
        assert w.t[0] >= 0.5 * k and (k == 0 or t[first - 1] < 0.5 * k)  # the first sample at or after
        if k:
            assert np.array_equal(w.history[0], t[:first]) and np.array_equal(w.history[1], run.u[:first])
    preds = predict(compile_for(load_spec(), run), windows)
    assert [p.shape for p in preds] == [w.y.shape for w in windows]


def test_an_irregular_run_on_the_physics_grid_continues_exactly_through_its_windows():
    """Sample steps of 1, 2 or 3 timesteps (2.5 ... 7.5 ms): irregular, simulated at the sample
    times, but every switch on the physics grid of the run and of each window alike, so a window
    with its history continues the whole run to WINDOW_TOL as a regular one does."""
    steps = np.random.default_rng(2).integers(1, 4, 800)
    t = np.concatenate([[0], np.cumsum(steps)]) * load_spec().option.timestep
    _check_continuation(_delayed_twin(), _irregular_chirp(t[t <= 4.0]), 8)
