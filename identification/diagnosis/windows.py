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
rotor and the play). So a run is cut only where its scores need it: :func:`chaotic_runs` tells,
on the model under test, which runs amplify an error of their start (more than e-fold over the
run); the others (every run of the virtual lab, whose links never pass over the top) are scored
whole, where the play and every other state evolve as they do on the rig.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from identification.compare import replays
from identification.experiments import Experiment
from twin.errors import OptionError

WINDOW_SECONDS = 0.5
"""Length of a shooting window (s): short enough that an initial-state error of the size of the
sensor noise (~1.4 mrad: the MJCF's sensor chain, scripts/lyapunov.py) grows at most a
few-fold over a window where the double pendulum is chaotic, long enough (100 samples at 5 ms,
most of one ~0.6 s swing of link 2) that a window's readings fix its own start angles and
velocities.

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

    A run with two or more free joints that replays its commands is cut at the first sample at or
    after each multiple of ``seconds`` from its start; a remainder shorter than half a window joins
    the last one, so a run shorter than 1.5 windows stays whole. Each window after a run's first
    carries the run's commands before it as its ``history`` (after the run's own history, if
    any), is named ``f"{run}@{t0:.2f}s"`` (t0 its first sample time, s) and keeps the run's kind,
    split, inputs, outputs and held joints; its ``source`` names the file and the window. Irregular
    runs are cut at their sample times and keep their nominal period. A run with one free joint
    (a single pendulum, whose errors grow linearly) and a closed-loop record that re-runs its
    controller (whose internal state a window could not restore) stay whole.
    """
    if isinstance(seconds, bool) or not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise OptionError(f"shooting windows: seconds = {seconds!r} must be a positive number")
    out: list[Experiment] = []
    for exp in experiments:
        out.extend(_cut(exp, float(seconds)) if len(exp.free_outputs) >= 2 and replays(exp) else [exp])
    return out


_PERTURBATION = 1e-6  # rad: the start error whose growth chaotic_runs measures (far below any nonlinearity)


def growth(spec, exp: Experiment, *, nthread: int = 1) -> float:
    """How much a small error of the start grows over run ``exp`` on ``spec``: the largest
    separation of the free joints' simulated angles from two starts 1e-6 rad apart (every free
    joint moved), over 1e-6. Both start from rest at the first reading."""
    from identification.compare import simulate_experiments

    if len(exp.free_outputs) < 2 or not replays(exp):
        return 1.0
    start = {n: (float(exp.y[0, exp.outputs.index(n)]), 0.0) for n in exp.free_outputs}
    moved = {n: (a + _PERTURBATION, v) for n, (a, v) in start.items()}
    base, other = simulate_experiments(spec, [exp, exp], initial=[start, moved], nthread=nthread)
    cols = [exp.outputs.index(n) for n in exp.free_outputs]
    sep = np.abs(base[:, cols] - other[:, cols])
    return float(np.nanmax(sep)) / _PERTURBATION if np.all(np.isfinite(sep)) else math.inf


def chaotic_runs(spec, experiments: Sequence[Experiment]) -> list[Experiment]:
    """The runs of ``experiments`` whose start error grows more than e-fold on ``spec``
    (:func:`growth`): over such a run the fitted start no longer pins the trajectory to the noise."""
    return [e for e in experiments if growth(spec, e) > math.e]


def diagnosis_windows(spec, experiments: Sequence[Experiment], *, seconds: float = WINDOW_SECONDS) -> list[Experiment]:
    """``experiments`` with the chaotic runs on ``spec`` (:func:`chaotic_runs`) cut into windows."""
    cut = {e.name for e in chaotic_runs(spec, experiments)}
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
