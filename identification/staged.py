"""``rotpend identify``: staged white-box identification of the MJCF, as in the seed (3.1).

Stages (each fits only what its experiments excite, on the train runs, estimating every run's
initial angles and velocities; each stage starts from the previous one's values and initial
states):

1. free swings (theta1 held): link 2 alone, P2 th2'' + b2 th2' - g2 sin(th1 + th2) = 0. Only the
   ratios w2 = g2/P2 (1/s^2) and d2 = b2/P2 (1/s) enter: they are fitted, P2 stays.
2. motor steps (theta2 held): one rigid body, J th1'' + b1 th1' - G sin th1 = km z,
   tau_e z' = u - z, with J = P1 + P2 + 2 P3 and G = g1 + g2 at theta2 = 0. Fitted: J, G, b1,
   tau_e, and g2 (the scale of link 2, its swing ratios kept) when link 2 was held at two angles
   (folded back, G = g1 - g2: the gravity torque of the two holds tells g2).
3. unconstrained runs: the split of J and G between the links, P2 and P3, keeping J, G, w2, d2.
4. polish (optional): all free combinations together on all train runs, from both sides of the
   lag mirror (below); the lower cost is kept.

Identifiability. The equations are invariant under scaling P1, P2, P3, g1, g2, b1, b2 and km by
one common factor (the motor torque is never measured, only angles): the data fix 8 of the 9
combinations, not 9 (NOTES erratum 3 says 9). One combination, the *reference* (km by default),
is therefore held at the model's value: that is a stated prior, like the mass split, and what the
data determine are the ratios X/km and tau_e. l2 does not enter at all; within each link
(m, c, I) is split with the prior's masses (:func:`identification.fitting.split_identifiable`).

The lag mirror. The command reaches theta1 through two first-order lags in series, the motor's
tau_e (~10 ms) and link 1's J/b1 (~2.5 ms, link 1 is heavily damped): 1/((tau_e s + 1)(J/b1 s + 1))
is symmetric in them, so a fit has a mirror optimum with the two exchanged. Only gravity and the
reaction of link 2, which act between the lags, break the symmetry (see :func:`_mirror_polish`).

Start values. Every stage starts from a data initializer that does not depend on the start table
beyond the reference and the P3/P2 ratio: a linear regression of th2'' on (sin, th2') of the free
swings gives w2, d2 (swing frequency and decay); a regression of the motor steps' filtered command
on (th1', sin th1) (per hold of theta2) over a grid of lags gives b1/km, G/km, g2/km and the
sum of the two lags, split 4:1 between tau_e and J/b1 (steady speed, gravity and rise). So the seed's Table 9 and Table 4 starts reach the same optimum.

A stage ends when an accepted step lowers the cost by less than 1e-7 of it: with N ~ 2e4
residuals of variance sigma^2 the cost is ~ N sigma^2 / 2, so the last step moved the estimate by
about sqrt(2 * 1e-7 * N / 2) ~ 0.05 of its standard deviation.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from identification.compare import simulate_experiments
from identification.experiments import Experiment
from identification.fitting import (
    IDENTIFIABLE,
    FitParameter,
    FitResult,
    fit,
    identifiable_parameter,
    split_identifiable,
    write_identifiable,
)
from identification.objective import PENALTY, started_state
from identification.rig_identify import identify_rig
from identification.rig_parameters import (
    in_rotpend_form,
)
from identification.stage_fit import (
    FTOL,
    MAX_NFEV,
    StageResult,
    effect_coordinates,
    ended_on_bound,
    fit_with_bar,
    interval_of,
)
from identification.tables import FitTable, fit_table
from twin.effects import add_effect, effects_present, size_scale
from twin.errors import DatasetError, OptionError, ParameterError
from twin.parameters import IdentifiableParameters, PhysicalParameters, read_identifiable, read_parameters
from twin.progress import say
from twin.reproducible import on_one_blas_thread

# The seed's parameter tables (SC42045 report): Table 4 "Estimated" and Table 9 "Theoretical".
# Table 9's I1 = 0.074 kg m^2 is implausible for a 0.125 kg, 0.1 m link (NOTES erratum 4).
START_TABLES: dict[str, dict[str, float]] = {
    "table4": dict(l1=0.0897, l2=0.1, m1=0.2, m2=0.087972, c1=0.01, c2=0.07, I1=0.01076, I2=0.0001,
                   b1=5.33518, b2=0.00004, km=39.2954, tau_e=0.01),
    "table9": dict(l1=0.1, l2=0.1, m1=0.125, m2=0.05, c1=-0.04, c2=0.06, I1=0.074, I2=0.00012,
                   b1=4.8, b2=0.0002, km=50.0, tau_e=0.03),
}  # fmt: skip
STARTS = ("model", *START_TABLES)
_TAU_GRID = np.geomspace(1e-3, 0.2, 40)  # s, candidate motor time constants for the initializer
_SG_WINDOW = 11  # samples (55 ms) of the Savitzky-Golay differentiator of the initializer
_MIRROR_ROUNDS = 3  # polishes from the mirror side at most (each only while the last one improved)
_MIRROR_DISTINCT = 1.5  # lags closer than this ratio: the mirror is the same point (no polish from it)
_START_ITERATIONS = 8  # stages 1-3 only give the polish its start values
_HORIZON = 1.0  # s: stage 3 first fits this much of each run (see identify)



@dataclass(frozen=True)
class IdentifyResult:
    """The fitted spec, its combinations and split, the stages, the fit tables and the budget."""

    spec: mujoco.MjSpec
    identifiable: IdentifiableParameters
    physical: PhysicalParameters
    reference: str
    stages: tuple[StageResult, ...]
    tables: tuple[FitTable, ...]
    interrupted: bool
    seconds: float
    steps: int
    physics_seconds: float = 0.0  # wall time inside mujoco.rollout
    effects: tuple[tuple[str, str, float], ...] = ()  # (effect, joint, fitted size) of the effects in the model
    interrupted_at: str = ""  # where Ctrl-C stopped the identification ("" if it was not interrupted)
    skipped: tuple[tuple[str, str], ...] = ()  # (stage title, why) of the stages with nothing to fit

    def at_bound(self) -> dict[str, str]:
        """Each parameter whose last fit ended on one of its bounds: "lower" or "upper"."""
        out: dict[str, str] = {}
        for stage in self.stages:
            for name in stage.fit.names:
                out.pop(name, None)
                if name in stage.at_bound:
                    out[name] = stage.at_bound[name]
        return out

    def effect_interval(self, effect: str, joint: str) -> tuple[float, float] | None:
        """95% interval of an effect's fitted size (from the last stage that fitted it), or None."""
        return interval_of(self.stages, f"{effect}@{joint}")


def start_parameters(name: str, spec: mujoco.MjSpec) -> PhysicalParameters:
    """Start values: ``"model"`` (the spec's own) or a seed table (``"table4"``, ``"table9"``)."""
    if name == "model":
        return read_parameters(spec)
    if name not in START_TABLES:
        raise OptionError(f"--start {name!r}: not one of {', '.join(STARTS)}")
    return PhysicalParameters(**START_TABLES[name], g=read_parameters(spec).g)


# -- stage coordinates (each apply changes its own coordinate and keeps the others) ---------------


def _coordinate(name: str, value: float, unit: str, setter: Callable[[IdentifiableParameters, float], dict],
                prior: PhysicalParameters, *, lower: float | None = None) -> FitParameter:  # fmt: skip
    def apply(spec: mujoco.MjSpec, v: float) -> None:
        ident = read_identifiable(spec)
        new = replace(ident, **setter(ident, float(v)))
        write_identifiable(spec, new, prior)
        _follow_link2(spec, new.P2 / ident.P2)

    value = float(value)
    return FitParameter(
        name=name,
        value=value,
        lower=value / 100 if lower is None else lower,
        upper=value * 100,
        scale=value,
        apply=apply,
        unit=unit,
    )


def _J(p: IdentifiableParameters) -> float:
    return p.P1 + p.P2 + 2 * p.P3


def _G(p: IdentifiableParameters) -> float:
    return p.g1 + p.g2


def _swing_coordinates(p: IdentifiableParameters, prior: PhysicalParameters) -> list[FitParameter]:
    return [
        _coordinate("g2/P2", p.g2 / p.P2, "1/s^2", lambda q, v: {"g2": v * q.P2}, prior),
        _coordinate("b2/P2", max(p.b2 / p.P2, 1e-3), "1/s", lambda q, v: {"b2": v * q.P2}, prior, lower=0.0),
    ]


def _step_coordinates(p: IdentifiableParameters, prior: PhysicalParameters, reference: str,
                      steps: Sequence[Experiment], *, lag: bool = True) -> list[FitParameter]:  # fmt: skip
    """J, G (and g2 with two holds), b1, km, tau_e (``lag=False``: tau_e held) but the reference.

    With a backlash gap in the model the steps do not tell tau_e: the rise of link 1 is the rotor
    crossing the gap and the link rattling in it under gravity, and the fitted lag follows the
    noise (two noise draws of the same four steps gave tau_e = 10.3 and 1.0 ms); it is held there
    and fitted by the polish, where the PRBS run separates it from J/b1."""
    out = [
        _coordinate("J", _J(p), "kg m^2", lambda q, v: {"P1": v - q.P2 - 2 * q.P3}, prior),
        _coordinate("G", _G(p), "N m", lambda q, v: {"g1": v - q.g2}, prior),
    ]
    if len({round(_hold(e), 6) for e in steps}) >= 2:  # link 2 held at two angles: its gravity torque shows
        out.append(_coordinate("g2", p.g2, "N m", _scale_link2, prior))
    names = ("b1", "km", "tau_e") if lag else ("b1", "km")
    out += [identifiable_parameter(n, getattr(p, n), prior=prior) for n in names if n != reference]
    return out


def _scale_link2(q: IdentifiableParameters, v: float) -> dict:
    """Link 2 scaled by k = v / g2 (its swing ratios and P3/P2 kept), J and G of theta2 = 0 kept."""
    k = v / q.g2
    return {"P2": q.P2 * k, "P3": q.P3 * k, "g2": v, "b2": q.b2 * k,
            "P1": _J(q) - k * (q.P2 + 2 * q.P3), "g1": _G(q) - v}  # fmt: skip


def _split_P2(q: IdentifiableParameters, v: float) -> dict:
    k = v / q.P2
    return {"P2": v, "g2": q.g2 * k, "b2": q.b2 * k, "P1": _J(q) - v - 2 * q.P3, "g1": _G(q) - q.g2 * k}


def _split_coordinates(p: IdentifiableParameters, prior: PhysicalParameters) -> list[FitParameter]:
    """Link 2's scale and coupling, and J again: the steps tell J poorly (the motor's fast pole
    -b1/J ~ -450 rad/s decays within one 5 ms sample), and the unconstrained runs, where link 1
    throws link 2, tell it well (demo data, backlash in the model: J from the steps 1.4x the truth;
    held, stage 3 ran link 2's scale to 1.7x and the train error stayed 35x the truth's; refitted, 5x)."""
    return [
        _coordinate("P2", p.P2, "kg m^2", _split_P2, prior),
        _coordinate("P3", p.P3, "kg m^2", lambda q, v: {"P3": v, "P1": _J(q) - q.P2 - 2 * v}, prior),
        _coordinate("J", _J(p), "kg m^2", lambda q, v: {"P1": v - q.P2 - 2 * q.P3}, prior),
    ]


# -- effects in the model ---------------------------------------------------------------------------


def shape_coordinates(spec: mujoco.MjSpec, labels: Sequence[str]) -> list[FitParameter]:
    """A FitParameter for each effect shape of ``labels`` ("backlash.rotor@theta1", twin.shapes),
    bounded by what ``spec`` can simulate (identification.diagnosis.candidate.shape_parameter)."""
    from identification.diagnosis.candidate import shape_parameter

    return [shape_parameter(spec, label) for label in labels]


def _follow_link2(spec: mujoco.MjSpec, k: float) -> None:
    """Scale the torque-like effects on theta2 (twin.effects.size_scale "g2": friction, drag,
    armature) by k, as a stage coordinate scales link 2 (P2, g2, b2 by k): the free swings'
    ratios, their decay included, stay what stage 1 fitted."""
    if k == 1.0:
        return
    for name, joint, value in effects_present(spec):
        if joint == "theta2" and size_scale(name, joint) == "g2":
            add_effect(spec, name, value * k, joint=joint)


def _gaps(spec: mujoco.MjSpec) -> list[tuple[str, str, float]]:
    return [(n, j, v) for n, j, v in effects_present(spec) if n == "backlash"]


def gap_closed(spec: mujoco.MjSpec) -> mujoco.MjSpec:
    """``spec`` itself, or a copy with its backlash removed: the rotor's inertia back on the link,
    the combinations as a rigid drive has them (and as a model without the gap was fitted)."""
    gaps = _gaps(spec)
    if not gaps:
        return spec
    out = spec.copy()
    for name, joint, _ in gaps:
        add_effect(out, name, 0.0, joint=joint)
    return out


# -- data initializer -----------------------------------------------------------------------------


def _derivatives(exp: Experiment, col: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w = min(_SG_WINDOW, len(exp.t) - (1 - len(exp.t) % 2))
    y = exp.y[:, col]
    if w < 5:
        raise DatasetError(f"{exp.source or exp.name}: too short to differentiate")
    from scipy.signal import savgol_filter

    d1 = savgol_filter(y, w, 3, deriv=1, delta=exp.h)
    d2 = savgol_filter(y, w, 3, deriv=2, delta=exp.h)
    sl = slice(w, len(y) - w)  # edges of the filter are one-sided
    return y[sl], d1[sl], d2[sl]


def init_swing(experiments: Sequence[Experiment]) -> tuple[float, float] | None:
    """(g2/P2 1/s^2, b2/P2 1/s) from th2'' = w2 sin(th1 + th2) - d2 th2' over the free swings."""
    rows, rhs = [], []
    for e in experiments:
        th2, d1, d2 = _derivatives(e, e.outputs.index("theta2"))
        phi = e.fixed.get("theta1", 0.0) + th2
        rows.append(np.column_stack([np.sin(phi), -d1]))
        rhs.append(d2)
    if not rows:
        return None
    (w2, d), *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    if not (w2 > 0 and math.isfinite(w2)):
        return None
    return float(w2), float(max(d, 0.0))


def _filtered(u: np.ndarray, tau: float, h: float) -> np.ndarray:
    a = math.exp(-h / tau)
    z = np.zeros_like(u)
    for k in range(1, len(u)):
        z[k] = a * z[k - 1] + (1 - a) * u[k - 1]
    return z


def _hold(e: Experiment) -> float:
    return float(e.fixed.get("theta2", 0.0))


def init_steps(experiments: Sequence[Experiment]) -> tuple[float, float, float, float] | None:
    """(J/km s^2, b1/km s, G/km, tau_e s) for link 2 held at theta2 = 0, from the motor steps.

    Link 1 is heavily damped: its inertia shows only above ~1/(2 pi J/b1) ~ 60 Hz, beyond what
    a smoothed second derivative resolves, so the regression fits one lag S, b1 th1' - G sin th1
    = km z with tau_s z' = u - z over a grid of S (steady speed, gravity, rise). S is the sum of
    the two lags tau_e + J/b1; the start splits it 4:1 (motor lag larger), and the polish tries
    the mirror side too. With steps at two or more holds h of theta2 the gravity term is
    g1 sin th1 + g2 sin(th1 + h) (:func:`init_steps_split` gives g2/km too).
    """
    out = init_steps_split(experiments)
    return None if out is None else out[:4]


_LAG_SHARE = 0.2  # share of the summed lag given to J/b1 in the start


def init_steps_split(experiments: Sequence[Experiment]) -> tuple[float, float, float, float, float | None] | None:
    """As :func:`init_steps`, plus g2/km when the steps hold theta2 at two or more angles (else None)."""
    if not experiments:
        return None
    holds = sorted({round(_hold(e), 6) for e in experiments})
    split = len(holds) >= 2
    data = []
    for e in experiments:
        th1, d1, _ = _derivatives(e, e.outputs.index("theta1"))
        w = (len(e.t) - len(th1)) // 2
        h = _hold(e)
        cols = [d1, -np.sin(th1), -np.sin(th1 + h)] if split else [d1, -np.sin(th1)]
        data.append((e, np.column_stack(cols), w))
    A = np.vstack([a for _, a, _ in data])
    best = None
    for tau in _TAU_GRID:
        z = np.concatenate([_filtered(e.u[:, 0], tau, e.h)[w : w + len(a)] for e, a, w in data])
        coef, *_ = np.linalg.lstsq(A, z, rcond=None)
        sse = float(np.sum((A @ coef - z) ** 2))
        if best is None or sse < best[0]:
            best = (sse, coef, tau)
    _, coef, lag = best  # type: ignore[misc]
    if split:
        b, g1, g2 = coef
        c, g2k = g1 + g2, float(g2)
    else:
        (b, c), g2k = coef, None
    if not b > 0:
        return None
    return float(_LAG_SHARE * lag * b), float(b), float(c), float((1 - _LAG_SHARE) * lag), g2k


def initial_guess(
    experiments: Sequence[Experiment], start: IdentifiableParameters, *, reference: str = "km"
) -> IdentifiableParameters:
    """Start combinations from the data where the data tell them (see module docstring).

    The scale comes from ``start``'s reference combination; the P3/P2 ratio and the link split of
    J and G come from ``start``; everything a free swing or a motor step shows comes from the runs.
    """
    swings = [e for e in experiments if _group(e) == "swing"]
    steps = [e for e in experiments if _group(e) == "step"]
    p = start
    sw = init_swing(swings)
    if sw is not None:
        p = replace(p, g2=sw[0] * p.P2, b2=max(sw[1] * p.P2, 1e-6 * p.P2))
    st = init_steps_split(steps)
    if st is not None:
        a, b, c, tau, g2k = st
        km = p.km if reference == "km" else None
        if km is None:  # the scale is fixed elsewhere: keep km/b1 ratio from start
            km = p.b1 / b
        J, G = a * km, c * km
        cand = p
        if g2k is not None and g2k > 0 and sw is not None:  # link 2's scale from its gravity torque
            k = g2k * km / p.g2
            cand = replace(cand, P2=p.P2 * k, P3=p.P3 * k, g2=p.g2 * k, b2=p.b2 * k)
        P1 = J - cand.P2 - 2 * cand.P3
        g1 = G - cand.g2
        cand = replace(cand, b1=b * km, km=km, tau_e=tau)
        if P1 > 0.05 * J:
            cand = replace(cand, P1=P1)
        if g1 > 0:
            cand = replace(cand, g1=g1)
        try:
            split_identifiable(cand, _prior_for(cand))
            p = cand
        except ParameterError:
            pass
    return p


def _start_cost(spec: mujoco.MjSpec, runs: Sequence[Experiment], nthread: int,
                initial: Mapping[str, Mapping[str, tuple[float, ...]]] | None = None,
                weights: Mapping[str, float] | None = None) -> float:  # fmt: skip
    """Sum of squared angle residuals (rad^2, each joint's times ``weights``[joint]^2 when given)
    of ``runs`` simulated on ``spec`` from ``initial`` (per run name,
    identification.compare.predict's states; default and missing: the first readings at rest):
    the cheap comparison of two start points (one rollout of the train runs)."""
    runs = [e for e in runs if _group(e) in _TITLES]
    states = [(initial or {}).get(e.name) for e in runs]
    total = 0.0
    for e, y in zip(runs, simulate_experiments(spec, runs, initial=states, nthread=nthread), strict=True):
        cols = [e.outputs.index(n) for n in e.free_outputs]
        r = e.y[:, cols] - y[:, cols]
        r = np.where(np.isfinite(r), r, PENALTY)
        if weights:
            r = r * np.array([weights.get(n, 1.0) for n in e.free_outputs])
        total += float(np.sum(r**2))
    return total


def _better_start(current: mujoco.MjSpec, known: dict, other: tuple[mujoco.MjSpec, Mapping] | None,
                  runs: Sequence[Experiment], nthread: int,
                  weights: Mapping[str, float] | None = None) -> tuple[mujoco.MjSpec, dict, bool]:  # fmt: skip
    """(spec, initial states per run, whether ``other`` was taken): of the stages' end
    (``current`` with the ``known`` states) and ``other`` (a model and its runs' states) the one of
    lower cost on ``runs`` (:func:`_start_cost` with ``weights``)."""
    if other is None:
        return current, known, False
    spec, states = other
    theirs = {n: {j: started_state(x) for j, x in v.items()} for n, v in states.items()}
    mine = {n: {j: started_state(x) for j, x in v.items()} for n, v in known.items()}
    if _start_cost(spec, runs, nthread, theirs, weights) < _start_cost(current, runs, nthread, mine, weights):
        return spec.copy(), {**known, **theirs}, True
    return current, known, False


def _prior_for(p: IdentifiableParameters) -> PhysicalParameters:
    return PhysicalParameters(l1=0.1, m1=0.2, c1=0.01, I1=0.01, b1=p.b1, m2=0.088, c2=0.07, I2=1e-4,
                              b2=p.b2, km=p.km, tau_e=p.tau_e, g=p.g)  # fmt: skip


# -- the two lags ------------------------------------------------------------------------------------


def _lag_swap(q: IdentifiableParameters) -> IdentifiableParameters | None:
    """The combinations with the motor lag tau_e and the link-1 time constant J/b1 exchanged; None
    when that is unphysical or the two lags are within a ratio _MIRROR_DISTINCT of each other (the
    exchanged point then lies in the same basin and a polish from it only repeats the first)."""
    lags = sorted((q.tau_e, _J(q) / q.b1))
    if lags[1] < _MIRROR_DISTINCT * lags[0]:
        return None
    P1 = q.tau_e * q.b1 - q.P2 - 2 * q.P3
    if P1 <= 0:
        return None
    return replace(q, P1=P1, tau_e=_J(q) / q.b1)


def _mirror_polish(spec: mujoco.MjSpec, runs: Sequence[Experiment], coords: Callable, known: dict,
                   prior: PhysicalParameters, *, max_nfev: int, nthread: int, quiet: bool,
                   weights: Mapping[str, float] | None = None) -> FitResult | None:  # fmt: skip
    """The polish restarted with the lags tau_e and J/b1 exchanged (None if the exchange is unphysical).

    The command reaches theta1 through two first-order lags in series, 1/((tau_e s + 1)(J/b1 s + 1)):
    symmetric in the two time constants, so the motor steps and the slow runs cannot say which is
    which and a fit started on the wrong side converges to a mirror optimum. Only what enters
    between the lags tells them apart (gravity and the reaction torque of link 2 act on link 1
    after the motor lag): on the default virtual lab the mirror optimum is worse by
    delta chi^2 = 2 delta cost / sigma^2 ~ 26, clear but only after every combination and initial
    state is refitted (the mirror keeps the sum of the lags, not each one; at the first side's
    other values the comparison can go either way). So the polish is restarted from the mirror of
    its result, and again from the mirror of that while it improves (a start far off, e.g. the
    seed's Table 9, may leave the first polish short of its side's optimum; the second exchange
    starts it again from the other side's converged initial states); the lowest cost is kept.
    """
    q = read_identifiable(spec)
    other = _lag_swap(q)
    if other is None:
        return None
    candidate = spec.copy()
    try:
        write_identifiable(candidate, other, prior)
    except ParameterError:
        return None
    _say(f"identify: polish from the mirror side (tau_e = {other.tau_e * 1e3:.3g} ms, "
         f"J/b1 = {_J(other) / other.b1 * 1e3:.3g} ms)", quiet)  # fmt: skip
    try:
        result, _ = fit_with_bar("stage 4 polish from the mirror side", quiet, candidate, runs,
                                  coords(other, candidate), estimate_initial=True, estimate_initial_angles=True,
                                  initial=[known.get(e.name) for e in runs], max_nfev=max_nfev, ftol=FTOL,
                                  nthread=nthread, weights=weights)  # fmt: skip
    except ParameterError:
        return None
    return result


# -- the staged identification ---------------------------------------------------------------------


def _first_seconds(e: Experiment, seconds: float) -> Experiment:
    """The first ``seconds`` of run ``e`` (all of it if shorter)."""
    n = min(len(e.t), round(seconds / e.h) + 1)
    return replace(e, t=e.t[:n], u=e.u[:n], y=e.y[:n])


def _group(e: Experiment) -> str:
    if "theta1" in e.fixed:
        return "swing"
    if "theta2" in e.fixed:
        return "step"
    if e.kind == "closed_loop":
        return "closed_loop"
    return "free"


_TITLES = {
    "swing": "link 2: free swings, theta1 held (seed Tables 1, 6)",
    "step": "motor: steps, theta2 held (seed Tables 2, 7)",
    "free": "link 1: unconstrained runs (seed Tables 3, 8)",
}
_KINDS = {
    "swing": "train runs with theta1 held",
    "step": "train runs with theta2 held",
    "free": "unconstrained open-loop train runs",
    "polish": "train runs of the other stages",
}



def _say(message: str, quiet: bool) -> None:
    say(message, quiet=quiet)



@on_one_blas_thread
def identify(
    spec: mujoco.MjSpec,
    experiments: Sequence[Experiment],
    *,
    start: PhysicalParameters | None = None,
    reference: str = "km",
    polish: bool = True,
    max_nfev: int = MAX_NFEV,
    nthread: int = 2,
    quiet: bool = False,
    initialize: bool = True,
    groups: Sequence[str] | None = None,
    mirror: bool = True,
    tables: bool = True,
    polish_nfev: int | None = None,
    stage_intervals: bool = True,
    fresh_intervals: bool = True,
    polish_start: tuple[mujoco.MjSpec, Mapping[str, Mapping[str, tuple[float, ...]]]] | None = None,
    shapes: Sequence[str] = (),
    weights: Mapping[str, float] | None = None,
) -> IdentifyResult:
    """Staged identification of ``spec``'s nine combinations from the dataset's train runs.

    ``start`` gives the start values and the mass prior (default: the spec's own); the
    ``reference`` combination is held at the *spec's* value (the common scale the data cannot fix).
    Closed-loop records are not used (they are for ``rotpend arx``). Progress goes to stderr
    unless ``quiet``. Ctrl-C ends the current stage at its best point, skips the rest and returns
    what was reached (``interrupted=True``).

    Effects in ``spec`` (twin.effects.effects_present) have their sizes fitted too, in every stage
    whose experiments exercise them (:func:`exercised`); the result lists them with intervals.
    ``initialize=False`` starts from ``spec``'s own combinations instead of the data initializer
    (to refit a model already identified, e.g. with an effect added); ``groups`` picks stages by
    group ("swing", "step", "free", "polish"; default all); ``mirror=False`` skips the polish from
    the lag mirror; ``tables=False`` skips the fit tables (and the fit of the test runs' initial
    states they need); ``polish_nfev`` bounds the polish's iterations (default ``max_nfev``);
    ``stage_intervals=False`` computes uncertainties in the last stage only (a candidate refit
    reads its effect's from there; the others would cost a Jacobian each); ``fresh_intervals=False``
    takes them from the last Jacobian the solver computed, not a fresh one at the end point
    (identification.fitting.fit ``fresh_jacobian``). ``polish_start``: a second start for the
    polish, a model of ``spec``'s structure and its runs' initial states (by run name); the polish
    starts from whichever of it and the stages' end has the lower cost on the polish runs, so a
    refit of a fitted model never ends above that model. ``shapes``: effect shapes
    ("backlash.rotor@theta1", twin.shapes) the polish fits as well. ``weights``: each joint's
    residuals times weights[joint] in every fit and start comparison; default each joint's noise
    floor on the train runs relative to the least noisy joint's
    (identification.diagnosis.noise.relative_weights): the fits are then maximum-likelihood when
    the joints' sensors differ, and on alike sensors the weights are exactly 1 (residuals in rad).
    ``{}`` fits in rad whatever the sensors. (Another rig's MAP fit, :func:`identify_rig`, weighs
    by 1 / noise sd, as its priors need, and takes no ``weights``.)

    Stage 3 first fits the first ``_HORIZON`` s of each unconstrained run, then the whole runs
    from there: a swing-up is chaotic, and from start values a few percent off the whole run's
    cost has local minima that its first second does not have. Initial states estimated in a
    stage are where the later stages start theirs.
    """
    if reference not in IDENTIFIABLE:
        raise OptionError(f"--reference {reference!r}: not one of {', '.join(IDENTIFIABLE)}")
    if not in_rotpend_form(spec):
        return identify_rig(spec, experiments, max_nfev=max_nfev, nthread=nthread, quiet=quiet, tables=tables,
                            fresh_intervals=fresh_intervals)  # fmt: skip
    t_start = time.perf_counter()
    model_ident = read_identifiable(spec)
    prior = start if start is not None else read_parameters(spec)
    p0 = replace(prior.identifiable(), **{reference: getattr(model_ident, reference)})
    train = [e for e in experiments if e.split == "train"]
    by_group = {g: [e for e in train if _group(e) == g] for g in ("swing", "step", "free")}
    if not any(by_group.values()):
        raise DatasetError("dataset: no train experiments to identify from (closed-loop records are not used)")
    if weights is None:
        weights = _noise_weights(by_group, quiet)
    current = _starting_model(spec, train, p0, prior, reference=reference, initialize=initialize, nthread=nthread,
                              weights=weights, quiet=quiet)  # fmt: skip
    plan = _plan(by_group, prior, reference, gapped=bool(_gaps(spec)), polish=polish)
    if groups is not None:
        plan = [row for row in plan if row[1] in groups]
    effects = [(n, j) for n, j, _ in effects_present(spec)]
    if effects:
        _say("identify: effects in the model, fitted with the stages that exercise them: "
             + ", ".join(f"{n}@{j}" for n, j in effects), quiet)  # fmt: skip
    run = _Staging(current)
    opts = _StageOptions(max_nfev=max_nfev, polish_nfev=polish_nfev, nthread=nthread, quiet=quiet, weights=weights,
                         stage_intervals=stage_intervals, fresh_intervals=fresh_intervals,
                         polished=any(row[1] == "polish" for row in plan), last=plan[-1][0] if plan else "")  # fmt: skip
    _run_plan(run, plan, opts, shapes=tuple(shapes), polish_start=polish_start,
              mirror=mirror and reference not in ("P1", "tau_e"), prior=prior)  # fmt: skip
    fit_tables = _fit_tables(run, experiments, nthread=nthread, quiet=quiet) if tables and not run.interrupted else ()
    ident = read_identifiable(run.current)
    return IdentifyResult(
        spec=run.current,
        identifiable=ident,
        physical=split_identifiable(ident, prior),
        reference=reference,
        stages=tuple(run.stages),
        tables=tuple(fit_tables),
        interrupted=run.interrupted,
        seconds=time.perf_counter() - t_start,
        steps=run.steps,
        physics_seconds=run.physics,
        effects=tuple((n, j, float(v)) for n, j, v in effects_present(run.current)),
        interrupted_at=run.interrupted_at,
        skipped=tuple(run.skipped),
    )


def _run_plan(run: _Staging, plan, opts: _StageOptions, *, shapes: tuple[str, ...], polish_start, mirror: bool,
              prior: PhysicalParameters) -> None:  # fmt: skip
    """Each stage of ``plan`` in turn on ``run`` (a stage without runs is recorded as skipped), the
    lag mirror's rounds after stage 4 when ``mirror``; Ctrl-C (``run.interrupted``) ends the plan."""
    for title, group, exps, base in plan:
        if not exps:
            run.skipped.append((title, f"no {_KINDS[group]}"))
            continue
        coords = functools.partial(_stage_coordinates, base=base, group=group, shapes=shapes)
        _stage(run, title, group, exps, coords, opts, polish_start=polish_start)
        if run.interrupted:
            return
        if mirror and title.startswith("stage 4"):
            _mirror_rounds(run, title, exps, coords, prior, opts)
            if run.interrupted:
                return


@dataclass
class _Staging:
    """What the stages of one identification have reached so far: the model, each run's initial
    state, the predictions of the last stage that fitted each run, the stages' results, the
    simulated steps and rollout seconds, and where Ctrl-C stopped it."""

    current: mujoco.MjSpec
    known: dict[str, dict[str, tuple[float, ...]]] = field(default_factory=dict)
    final_preds: dict[str, np.ndarray] = field(default_factory=dict)
    stages: list[StageResult] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    steps: int = 0
    physics: float = 0.0
    interrupted: bool = False
    interrupted_at: str = ""

    def took(self, result: FitResult) -> None:
        self.steps += result.steps
        self.physics += result.physics_seconds

    def stopped(self, where: str, quiet: bool) -> None:
        self.interrupted, self.interrupted_at = True, where
        _say("identify: interrupted, keeping the best model so far", quiet)

    def predicted(self, exps: Sequence[Experiment], result: FitResult) -> None:
        """Runs ``exps`` fitted by ``result``: their states and predictions; the other runs'
        predictions are dropped (the fit moved the model under them)."""
        for e, init, pred in zip(exps, result.initial, result.predictions, strict=True):
            self.known[e.name] = dict(init)
            self.final_preds[e.name] = pred
        changed = {e.name for e in exps}
        for name in [n for n in self.final_preds if n not in changed]:
            del self.final_preds[name]


@dataclass(frozen=True)
class _StageOptions:
    """The options of :func:`identify` that every stage reads (see there); ``polished``: the plan
    ends in a polish, ``last``: the last stage's title."""

    max_nfev: int
    polish_nfev: int | None
    nthread: int
    quiet: bool
    weights: Mapping[str, float] | None
    stage_intervals: bool
    fresh_intervals: bool
    polished: bool
    last: str

    def iterations(self, group: str) -> int:
        """A stage's iteration budget: the polish's, or (stages 1-3 only give a polish its start
        values) at most _START_ITERATIONS before a polish."""
        if group == "polish":
            return self.max_nfev if self.polish_nfev is None else self.polish_nfev
        return self.max_nfev if not self.polished else min(self.max_nfev, _START_ITERATIONS)


def _noise_weights(by_group: Mapping[str, Sequence[Experiment]], quiet: bool) -> dict[str, float]:
    from identification.diagnosis.noise import noise_floor, relative_weights

    weights = relative_weights(noise_floor([e for runs in by_group.values() for e in runs]))
    if any(w != 1.0 for w in weights.values()):
        _say("identify: residuals weighed by the joints' noise floors: "
             + ", ".join(f"{j} {w:g}" for j, w in weights.items()), quiet)  # fmt: skip
    return weights


def _starting_model(spec: mujoco.MjSpec, train: Sequence[Experiment], p0: IdentifiableParameters,
                    prior: PhysicalParameters, *, reference: str, initialize: bool, nthread: int,
                    weights: Mapping[str, float] | None, quiet: bool) -> mujoco.MjSpec:  # fmt: skip
    """``spec`` at the stages' start values: the data initializer's, or ``p0`` where those cost
    more on the train runs; ``spec``'s own combinations when not ``initialize``."""
    origin = "start from the model"
    current = spec.copy()
    if initialize:
        p = initial_guess(train, p0, reference=reference)
        start_spec = spec.copy()
        write_identifiable(start_spec, p0, prior)
        write_identifiable(current, p, prior)
        init_cost = _start_cost(current, train, nthread, weights=weights)
        start_cost = _start_cost(start_spec, train, nthread, weights=weights)
        origin = "data initializer"
        if start_cost < init_cost:  # an effect the regression does not model (backlash) spoilt it
            p, current = p0, start_spec
            origin = f"start values (train RSS {start_cost:.4g} rad^2 < data initializer's {init_cost:.4g})"
    else:
        p = read_identifiable(spec)
        write_identifiable(current, p, prior)
    _say(f"identify: {origin} " + ", ".join(f"{k}={v:.4g}" for k, v in p.as_dict().items()), quiet)
    return current


_Plan = list[tuple[str, str, list[Experiment], Callable[[IdentifiableParameters], list[FitParameter]]]]


def _plan(by_group: Mapping[str, list[Experiment]], prior: PhysicalParameters, reference: str, *, gapped: bool,
          polish: bool) -> _Plan:  # fmt: skip
    """The stages: (title, group, runs, their combinations' coordinates at given values)."""
    plan: _Plan = [
        ("stage 1 " + _TITLES["swing"], "swing", by_group["swing"], lambda q: _swing_coordinates(q, prior)),
        ("stage 2 " + _TITLES["step"], "step", by_group["step"],
         lambda q: _step_coordinates(q, prior, reference, by_group["step"], lag=not gapped)),
        ("stage 3 " + _TITLES["free"], "free", by_group["free"], lambda q: _split_coordinates(q, prior)),
    ]  # fmt: skip
    if polish:
        everything = by_group["swing"] + by_group["step"] + by_group["free"]
        plan.append(("stage 4 polish: all combinations, all train runs", "polish", everything,
                     lambda q: [identifiable_parameter(n, getattr(q, n), prior=prior) for n in IDENTIFIABLE
                                if n != reference]))  # fmt: skip
    return plan


def _stage_coordinates(q: IdentifiableParameters, s: mujoco.MjSpec, *, base: Callable, group: str,
                       shapes: tuple[str, ...]) -> list[FitParameter]:  # fmt: skip
    """A stage's parameters at combinations ``q`` of model ``s``: its combinations' coordinates
    (``base``), the sizes of the effects its runs exercise and, in the polish, the ``shapes``."""
    return base(q) + effect_coordinates(s, group) + (shape_coordinates(s, shapes) if group == "polish" else [])


def _stage(run: _Staging, title: str, group: str, exps: list[Experiment], coords: Callable,
           opts: _StageOptions, *, polish_start) -> None:  # fmt: skip
    """One stage fitted on ``exps`` from ``run``'s model and states, its result recorded in ``run``
    (stage 3 first on each run's first _HORIZON s; the polish from the better of the stages' end
    and ``polish_start``)."""
    _say(f"identify: {title} ({len(exps)} runs)", opts.quiet)
    t0 = time.perf_counter()
    if group == "free" and _HORIZON > 0:
        short = [_first_seconds(e, _HORIZON) for e in exps]
        _say(f"identify:   first the first {_HORIZON:g} s of each run", opts.quiet)
        pre, where = fit_with_bar(f"{title}, its first {_HORIZON:g} s", opts.quiet, run.current, short,
                                   coords(read_identifiable(run.current), run.current), estimate_initial=True,
                                   estimate_initial_angles=True, initial=[run.known.get(e.name) for e in exps],
                                   max_nfev=_START_ITERATIONS, ftol=FTOL, nthread=opts.nthread, uncertainties=False,
                                   weights=opts.weights)  # fmt: skip
        run.took(pre)
        run.current = pre.spec
        for e, init in zip(exps, pre.initial, strict=True):
            run.known[e.name] = dict(init)
        if pre.interrupted:
            run.stopped(where, opts.quiet)
            return
    if group == "polish":
        run.current, run.known, taken = _better_start(run.current, run.known, polish_start, exps, opts.nthread,
                                                      opts.weights)  # fmt: skip
        if taken:
            _say("identify:   the polish starts from the given model (lower cost than the stages' end)", opts.quiet)
    params = coords(read_identifiable(run.current), run.current)
    result, where = fit_with_bar(title, opts.quiet, run.current, exps, params, estimate_initial=True,
                                  estimate_initial_angles=True, initial=[run.known.get(e.name) for e in exps],
                                  max_nfev=opts.iterations(group), ftol=FTOL, nthread=opts.nthread,
                                  uncertainties=opts.stage_intervals or title == opts.last,
                                  fresh_jacobian=opts.fresh_intervals, weights=opts.weights)  # fmt: skip
    run.took(result)
    run.current = result.spec
    run.predicted(exps, result)
    run.stages.append(StageResult(title, tuple(e.name for e in exps), result, read_identifiable(run.current),
                                  time.perf_counter() - t0, ended_on_bound(params, result)))  # fmt: skip
    if result.interrupted:
        run.stopped(where, opts.quiet)


class _Recording:
    """A stage's coordinates (:func:`_stage_coordinates`) that keep the last parameters they made."""

    def __init__(self, coords: Callable) -> None:
        self.coords, self.params = coords, []

    def __call__(self, q: IdentifiableParameters, s: mujoco.MjSpec) -> list[FitParameter]:
        self.params = self.coords(q, s)
        return self.params


def _mirror_rounds(run: _Staging, title: str, exps: list[Experiment], coords: Callable, prior: PhysicalParameters,
                   opts: _StageOptions) -> None:  # fmt: skip
    """The polish (``run``'s last stage) restarted from the mirror of its best so far while that
    improves, at most _MIRROR_ROUNDS times (:func:`_mirror_polish`); the best kept in ``run``."""
    last = run.stages[-1]
    result, params, t0 = last.fit, None, time.perf_counter() - last.seconds  # t0: the stage's start
    exchanges = 0
    recorded = _Recording(coords)
    for _ in range(_MIRROR_ROUNDS):
        mirror = _mirror_polish(run.current, exps, recorded, run.known, prior, max_nfev=opts.max_nfev,
                                nthread=opts.nthread, quiet=opts.quiet, weights=opts.weights)  # fmt: skip
        if mirror is None:
            break
        run.took(mirror)
        if mirror.interrupted:
            run.interrupted = True
            run.interrupted_at = f"{title}, its restart from the mirror side (the better side is kept)"
            break
        _say(f"identify: polish cost {result.cost:.8g}, from the mirror side {mirror.cost:.8g}", opts.quiet)
        if not mirror.cost < result.cost:
            break
        exchanges += 1
        result, run.current, params = mirror, mirror.spec, recorded.params
        run.predicted(exps, mirror)  # the polish's runs: the predictions of no other run are left
    side = f"{title} (polished from both sides of the tau_e <-> J/b1 mirror, exchanged {exchanges}x)"
    bounds = last.at_bound if params is None else ended_on_bound(params, result)
    run.stages[-1] = StageResult(side, last.experiments, result, read_identifiable(run.current), time.perf_counter() - t0,
                                 bounds)  # fmt: skip


def _fit_tables(run: _Staging, experiments: Sequence[Experiment], *, nthread: int, quiet: bool) -> list[FitTable]:
    """The fit tables per group on the final model: each run's last stage's predictions, the
    others' (test runs, runs of earlier stages) from initial states fitted on the final model.
    Empty when Ctrl-C stops that fit (``run`` then says so)."""
    scored = [e for e in experiments if _group(e) in _TITLES]
    todo = [e for e in scored if e.name not in run.final_preds]
    preds = dict(run.final_preds)
    if todo:
        _say(f"identify: initial states of {len(todo)} runs for the fit tables", quiet)
        try:
            ev = fit(run.current, todo, [], estimate_initial=True, estimate_initial_angles=True,
                     initial=[run.known.get(e.name) for e in todo], max_nfev=10, ftol=FTOL, nthread=nthread)  # fmt: skip
        except KeyboardInterrupt:
            run.interrupted = True
        else:
            run.took(ev)
            run.interrupted = ev.interrupted
            preds.update({e.name: y for e, y in zip(todo, ev.predictions, strict=True)})
        if run.interrupted:
            run.interrupted_at = "the fit tables, after every stage: the model is complete, the tables are not"
            return []
    return [fit_table(_TITLES[g], exps, [preds[e.name] for e in exps])
            for g in ("swing", "step", "free") if (exps := [e for e in scored if _group(e) == g])]  # fmt: skip
