"""Multiple shooting: runs cut into short windows, each simulated from a state estimated for it.

A double pendulum that swings over the top is chaotic: from a start wrong by the sensor noise its
simulation drifts away from the measured trajectory at the rate of its largest Lyapunov exponent,
however right the model, and a candidate model scored on a whole run is scored partly on how it
amplifies that error. Scored on windows (:func:`shooting_windows`), each started from its own
estimated state (:func:`identification.fitting.fit` with ``estimate_initial``), the residuals of
a right model stay at the noise (tests/test_windows.py: a swing-up at the true plant scores ~1
noise variance on windows where the whole run, from its fitted start, scores orders of magnitude
more), and grow with what the model lacks.

A window is an :class:`identification.experiments.Experiment`: a slice of a run whose ``history``
(the commands held before it) starts the motor's filter and the actuator's delay buffer where
the whole run has them (:func:`identification.experiments.prime_actuators`); the joints' angles
and velocities are what the fit estimates. Not restored: the play of a backlash (its hinge starts
centred and at rest; the fit moves the joint's angle and velocity, not how they split between the
rotor and the play). So a run is cut only where its scores need it (:func:`cut_runs`): the runs on
which the model under test amplifies an error of their start exponentially (:func:`chaotic_runs`,
more than e-fold over the run at their largest Lyapunov exponent), and the undriven ones
(:func:`undriven_runs`, a free swing), whose windows lose no state. An undriven pendulum is not
chaotic, but its period grows with its amplitude without bound toward the top, so a model that
dissipates energy at a slightly wrong rate drifts in phase at a growing rate, and once it is half a
period out the residual falls again as it swings back: the whole run's cost has a minimum at each
phase slip, and its deepest one for a wrong model can be no swing at all. Measured on the virtual
lab with a quadratic drag of 2e-5 N m s^2/rad^2 on theta2 hidden: from the same start, the model
without it is 0.5 rad off the truth after 0.5 s of a swing from 2.35 rad and 3.5 rad (antiphase)
after 1.5 s; the null refit on whole swings took link 2's damping to 69x and scored every candidate
near 0, on 0.5 s windows it took that damping to 1.8x and the drag's refit reached the noise floor at
2.003e-5. The driven runs of the virtual lab, whose links never pass over the top, are scored
whole, where the play and every other state evolve as they do on the rig.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import mujoco
import numpy as np
from mujoco import rollout

from identification.compare import replays
from identification.experiments import Experiment, addresses, compile_for, schedule, step_controls
from twin.errors import OptionError
from twin.rig import rig_of

WINDOW_SECONDS = 0.5
"""Length of a shooting window (s): short enough that an initial-state error of the size of the
sensor noise (~1.4 mrad: the MJCF's sensor chain, scripts/lyapunov.py) grows at most a
few-fold over a window where the double pendulum is chaotic, long enough (100 samples at 5 ms,
most of one ~0.6 s swing of link 2) that a window's readings fix its own start angles and
velocities. On an undriven run the same length keeps the phase error of a model whose period is
off by up to 30 % (0.6 s / (4 x 0.5 s)) within a quarter period over a window.

Measured by ``scripts/lyapunov.py``: the largest Lyapunov exponent lambda of the shipped twin, the
growth rate of a 1e-6 rad separation of two starts fitted while it is below 1e-3 rad. On the
virtual lab's driven runs (chirp, sine, sine_ramp, waveform, from down-down) lambda lies within
+-0.1 /s: link 2 never passes over the top there, and an error of the start neither grows nor
decays over a run. On drives that take link 2 over the top (sines of 0.4 ... 0.8 command near its
resonance) lambda is 0.7 ... 2.6 /s, median 1.2 /s: e-fold in 0.4 ... 1.4 s. Over 0.5 s a 1 mrad
error grows to 1.4 ... 3.7 mrad; over 1 s it would reach up to 13 mrad (nine noise sd), over a
whole 4 s run e^(4 lambda), 16 ... 30000-fold.
"""

_ON_BOUNDARY = 1e-6  # sample periods: a sample this close to a window boundary lies on it (text rounding of t)


def shooting_windows(experiments: Sequence[Experiment], *, seconds: float = WINDOW_SECONDS) -> list[Experiment]:
    """The runs cut into consecutive windows of about ``seconds`` (s), in order.

    A run that replays its commands is cut at the first sample at or after each multiple of
    ``seconds`` from its start; a remainder shorter than half a window joins the last one, so a run
    shorter than 1.5 windows stays whole. Each window after a run's first carries the run's
    commands before it as its ``history`` (after the run's own history, if any), is named
    ``f"{run}@{t0:.2f}s"`` (t0 its first sample time, s) and keeps the run's kind, split, inputs,
    outputs and held joints; its ``source`` names the file and the window. Irregular runs are cut
    at their sample times and keep their nominal period. A closed-loop record that re-runs its
    controller (whose internal state a window could not restore) stays whole. Which runs to cut
    is the caller's choice (:func:`cut_runs`).
    """
    if isinstance(seconds, bool) or not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise OptionError(f"shooting windows: seconds = {seconds!r} must be a positive number")
    out: list[Experiment] = []
    for exp in experiments:
        out.extend(_cut(exp, float(seconds)) if replays(exp) else [exp])
    return out


PERTURBATION = 1e-6  # rad, on every free angle
SMALL = 1e-3  # rad: the separation is fitted while below this (the linearized flow)
TRANSIENT = 0.25  # s: the perturbation turns into the fastest-growing direction first
_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS


def separation(spec: mujoco.MjSpec, exp: Experiment) -> tuple[np.ndarray, np.ndarray, float]:
    """(t (n,) s, separation (n,), excursion rad) at the physics steps of ``exp`` simulated from
    rest at its first reading and from the free angles moved by PERTURBATION (angles rad +
    velocities / omega); the excursion is the largest distance of a joint from its start."""
    model = compile_for(spec, exp)
    adr = addresses(model, exp)
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    for k, name in enumerate(exp.free_outputs):
        data.qpos[adr.qpos[k][0]] = exp.y[0, exp.outputs.index(name)]
    start = np.empty(mujoco.mj_stateSize(model, _STATE))
    mujoco.mj_getState(model, data, start, _STATE)
    moved = start.copy()
    moved[1 + np.array([q[0] for q in adr.qpos])] += PERTURBATION
    sched = schedule(exp.t, model.opt.timestep)
    ctrl = step_controls(model, exp, adr, sched, sched.nstep)
    states, _ = rollout.rollout(model, data, np.array([start, moved]), np.array([ctrl, ctrl]))
    rig = rig_of(model)
    omega = max(math.sqrt(j.gravity_torque / j.inertia) for j in rig.joints) or 1.0
    diff = states[1] - states[0]
    qpos, qvel = diff[:, 1 : 1 + model.nq], diff[:, 1 + model.nq : 1 + model.nq + model.nv]
    sep = np.sqrt(np.sum(qpos**2, axis=1) + np.sum((qvel / omega) ** 2, axis=1))
    excursion = float(np.max(np.abs(states[0, :, 1 : 1 + model.nq] - start[1 : 1 + model.nq])))
    return model.opt.timestep * np.arange(1, sched.nstep + 1), sep, excursion


def exponent(t: np.ndarray, sep: np.ndarray) -> tuple[float, float]:
    """(lambda 1/s, seconds fitted): slope of log(sep) after TRANSIENT while sep < SMALL."""
    large = np.flatnonzero(sep >= SMALL)
    end = int(large[0]) if len(large) else len(t)
    sel = slice(int(np.searchsorted(t, TRANSIENT)), end)
    if sel.stop - sel.start < 10:
        return float("nan"), 0.0
    slope = np.polyfit(t[sel], np.log(np.maximum(sep[sel], 1e-300)), 1)[0]
    return float(slope), float(t[sel.stop - 1] - t[sel.start])


def lyapunov_exponent(spec: mujoco.MjSpec, exp: Experiment) -> float:
    """The largest Lyapunov exponent (1/s) of run ``exp`` on ``spec`` (:func:`separation`,
    :func:`exponent`); 0 for a run with fewer than two free joints or too short to fit it."""
    if len(exp.free_outputs) < 2 or not replays(exp):
        return 0.0
    t, sep, _ = separation(spec, exp)
    lam, _ = exponent(t, sep)
    return lam if math.isfinite(lam) else 0.0


def chaotic_runs(spec: mujoco.MjSpec, experiments: Sequence[Experiment]) -> list[Experiment]:
    """The runs of ``experiments`` over which a start error grows more than e-fold on ``spec``
    (lambda T > 1, :func:`lyapunov_exponent`): on such a run the fitted start no longer pins the
    simulated trajectory to the measured one within the noise."""
    return [e for e in experiments if lyapunov_exponent(spec, e) * (e.t[-1] - e.t[0]) > 1.0]


def undriven_runs(spec: mujoco.MjSpec, experiments: Sequence[Experiment]) -> list[Experiment]:
    """The runs of ``experiments`` that no actuator of ``spec`` drives (every actuator goes with the
    held joints: a free swing) and whose free joints carry no backlash: a window of such a run
    loses no state (module doc)."""
    from identification.fitting import backlash_joints

    played = backlash_joints(spec)
    return [e for e in experiments
            if replays(e) and compile_for(spec, e).nu == 0 and not played.intersection(e.free_outputs)]  # fmt: skip


def cut_runs(spec: mujoco.MjSpec, experiments: Sequence[Experiment]) -> list[Experiment]:
    """The runs of ``experiments`` that multiple shooting cuts (module doc): chaotic on ``spec``
    (:func:`chaotic_runs`) or undriven (:func:`undriven_runs`), in their order."""
    names = {e.name for e in chaotic_runs(spec, experiments)} | {e.name for e in undriven_runs(spec, experiments)}
    return [e for e in experiments if e.name in names]


def diagnosis_windows(spec: mujoco.MjSpec, experiments: Sequence[Experiment], *, seconds: float = WINDOW_SECONDS) -> list[Experiment]:
    """``experiments`` with the runs :func:`cut_runs` names on ``spec`` cut into windows."""
    cut = {e.name for e in cut_runs(spec, experiments)}
    out: list[Experiment] = []
    for exp in experiments:
        out.extend(shooting_windows([exp], seconds=seconds) if exp.name in cut else [exp])
    return out


def _bounds(exp: Experiment, seconds: float) -> list[int]:
    """Sample indices where the windows of ``exp`` start, 0 first."""
    rel = exp.t - exp.t[0]
    count = max(1, math.floor((rel[-1] + exp.h) / seconds + 0.5))
    starts = np.searchsorted(rel, seconds * np.arange(count) - _ON_BOUNDARY * exp.h)
    return sorted(set(starts.tolist()) - {len(exp.t)})


def _cut(exp: Experiment, seconds: float) -> list[Experiment]:
    starts = _bounds(exp, seconds)
    if len(starts) < 2:
        return [exp]
    ends = [*starts[1:], len(exp.t)]
    if min(np.subtract(ends, starts)) < 2:
        raise OptionError(f"{exp.source or exp.name}: windows of {seconds:g} s hold fewer than two samples")
    out = []
    for lo, hi in zip(starts, ends, strict=True):
        t0 = float(exp.t[lo])
        out.append(replace(
            exp, name=f"{exp.name}@{t0:.2f}s", t=exp.t[lo:hi], u=exp.u[lo:hi], y=exp.y[lo:hi],
            source=f"{exp.source or exp.name} (window at {t0:.2f} s)", history=_history(exp, lo),
            period=exp.period if exp.regular else exp.h,
        ))  # fmt: skip
    return out


def _history(exp: Experiment, lo: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The commands held before sample ``lo`` of ``exp``: its own history, then u[:lo] from t[:lo]."""
    if lo == 0:
        return exp.history
    times, commands = exp.t[:lo], exp.u[:lo]
    if exp.history is not None:
        times = np.concatenate([exp.history[0], times])
        commands = np.concatenate([exp.history[1], commands])
    return times, commands
