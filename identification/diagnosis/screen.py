"""The score test: how much each candidate effect could lower the null fit's cost, from one step.

At the null fit (the model's own structure refitted, :func:`identification.diagnosis.refit.refit`
with ``keep_jacobian``) the residual r (noise units, prior rows included) is orthogonal to the
columns of its Jacobian J (every parameter and initial state). A candidate adds one column, its
effect's secant d = (r(v) - r) / v at a probe size v: effects such as dry friction and backlash
switch, so they have no derivative at size 0, and the secant is taken at PROBES across the
effect's typical range (at both signs for a signed effect, a sensor offset). With the columns of J
projected out (P), the one-step drop of the cost along d at a size s on the probe's side of 0 is
the Lagrange-multiplier (score) statistic

    drop = (P d . P r)^2 / (P d . P d)      (0 when the best s is on the other side),

and the probe itself, simulated in full, drops the cost by |P r|^2 - |P r(v)|^2 with the
parameters re-linearized; the screen keeps the larger over the probes. Its statistic is the
likelihood ratio the refit's test computes (identification.diagnosis.select.lr_statistic) for that
drop,

    statistic = n_eff ln(S / (S - drop)),

S the null's chi2 that the drop is of (its residual r: the train windows' and the priors' rows,
so S - drop >= |P r(v)|^2 > 0) and n_eff the train windows' effective sample count (n over the
residual's correlation time, identification.diagnosis.noise.correlation_time): chi-square with one
degree of freedom, on
the scale of the refit's LR whatever the residual's size in noise units (drop / tau alone would be
that LR times S / n, hundreds of times it far from the floor). It ranks the candidates; only the
refits decide.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from identification.compare import simulate_experiments
from identification.diagnosis.candidate import Candidate
from identification.diagnosis.refit import Data, Refit
from identification.experiments import Experiment
from identification.objective import PENALTY
from twin.effects import add_effect
from twin.errors import ModelError
from twin.mjwarnings import collected_warnings

PROBES = (0.15, 0.5, 0.85)
"""Probe sizes as fractions of each effect's log typical range: low, middle and high, so that a
switching effect is seen at a size where it acts (a backlash below the motion's play, dry friction
below the torques, change nothing)."""


@dataclass(frozen=True)
class Screen:
    """A candidate's score test: the predicted drop of the null cost (chi2, noise units), its
    ``statistic`` (:func:`lr_of_drop`: chi-square with one degree of freedom, the refit test's
    scale), and the size the step reaches (the effect's unit)."""

    candidate: Candidate
    drop: float
    statistic: float
    size: float


def lr_of_drop(drop: float, total: float, n_eff: float) -> float:
    """The likelihood ratio n_eff ln(S / (S - drop)) of a drop of the chi2 ``total`` = S (module
    doc); infinite for a drop that reaches S (an exact fit)."""
    rest = total - drop
    return n_eff * math.log(total / rest) if rest > 0 else math.inf


def probe_sizes(candidate: Candidate) -> tuple[float, ...]:
    """The probe sizes (the effect's unit): PROBES of the log typical range, and their negatives
    for a signed effect."""
    lo, hi = candidate.typical
    sizes = tuple(float(math.exp(math.log(lo) + f * math.log(hi / lo))) for f in PROBES)
    return sizes + tuple(-v for v in sizes) if candidate.signed else sizes


def probe_residual(task: tuple) -> np.ndarray | None:
    """The data residual (noise units, the null fit's row order) of the null model with one
    effect at one probe size, every window from the null fit's initial state; None when the effect
    cannot go into the model or the simulation fails. ``task``: (null xml, effect, place, size,
    train windows, initial states, floor): plain data, so it runs in any executor."""
    xml, effect, joint, size, runs, initial, floor = task
    spec = mujoco.MjSpec.from_string(xml)
    try:
        add_effect(spec, effect, size, joint=joint)
        with collected_warnings():
            preds = simulate_experiments(spec, runs, initial=initial, nthread=1)
    except (ModelError, ValueError):
        return None
    return data_residual(runs, preds, floor)


def data_residual(runs: Sequence[Experiment], preds: Sequence[np.ndarray], floor: Mapping[str, float]) -> np.ndarray:
    """Weighted residuals w (y - y_hat) in the order identification.fitting.fit stacks them:
    per run, its samples, each sample's free signals."""
    parts = []
    for exp, pred in zip(runs, preds, strict=True):
        cols = [exp.outputs.index(n) for n in exp.free_outputs]
        w = np.array([1.0 / floor.get(n, 1.0) for n in exp.free_outputs])
        r = (exp.y[:, cols] - pred[:, cols]) * w
        parts.append(np.where(np.isfinite(r), r, PENALTY * w).ravel())
    return np.concatenate(parts)


def projector(jacobian: np.ndarray) -> np.ndarray:
    """An orthonormal basis (n, rank) of the columns of ``jacobian`` (singular values below 1e-9 of
    the largest dropped: parameters the data do not reach)."""
    U, s, _ = np.linalg.svd(jacobian, full_matrices=False)
    return U[:, s > 1e-9 * s[0]] if len(s) and s[0] > 0 else U[:, :0]


def screen_one(candidate: Candidate, probes: Sequence[tuple[float, np.ndarray | None]], r: np.ndarray,
               Q: np.ndarray, n_eff: float) -> Screen:  # fmt: skip
    """The score test of ``candidate`` (module doc) from its probes' data residuals; ``r``: the
    null's residual, ``n_eff`` its train windows' effective sample count."""
    def perp(v: np.ndarray) -> np.ndarray:
        return v - Q @ (Q.T @ v)

    n_data = min(len(p) for _, p in probes if p is not None) if any(p is not None for _, p in probes) else 0
    r_p, total = perp(r), float(r @ r)
    best = Screen(candidate, 0.0, 0.0, 0.0)
    for size, rv in probes:
        if rv is None or len(rv) != n_data:
            continue
        rv_full = r.copy()
        rv_full[:n_data] = rv
        d = perp((rv_full - r) / size)
        dd, dr = float(d @ d), float(d @ r_p)
        step = -dr / dd if dd > 0 else 0.0
        linear = dr * dr / dd if step * size > 0 else 0.0
        simulated = float(r_p @ r_p) - float(perp(rv_full) @ perp(rv_full))
        for drop, reached in ((linear, step), (simulated, size)):
            if drop > best.drop:
                best = Screen(candidate, drop, lr_of_drop(drop, total, n_eff), reached)
    return best


def screen(null: Refit, candidates: Sequence[Candidate], data: Data, *, executor) -> list[Screen]:
    """The score test of every candidate at ``null`` (a refit with its Jacobian), best first."""
    if null.jacobian is None or null.residual is None:
        raise ValueError("screen: the null refit was made without keep_jacobian")
    tasks, owners = [], []
    for c in candidates:
        for v in probe_sizes(c):
            tasks.append((null.xml, c.effect, c.joint, v, data.train, null.initial, data.floor))
            owners.append((c, v))
    results = executor.map(probe_residual, tasks)
    Q = projector(null.jacobian)
    out = []
    for c in candidates:
        probes = [(v, rv) for (owner, v), rv in zip(owners, results, strict=True) if owner is c]
        out.append(screen_one(c, probes, null.residual, Q, null.train.n_eff))
    return sorted(out, key=lambda s: (-s.statistic, s.candidate.label))
