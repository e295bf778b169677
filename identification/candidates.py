"""Which physical effect is missing: refit each candidate effect on the train runs, score it on test.

For every effect of the library (:data:`twin.effects.EFFECTS`) on every joint or actuator it may go
on, :func:`evaluate_candidates` adds the effect to a copy of the model, refits its size together
with the identifiable parameters it interacts with (friction on joint 2 with b2, backlash with
P1/b1/km, delay with tau_e/km, ...) on the TRAIN runs, and scores the refitted model on the TEST
runs. A "parameters only" candidate refits the union of those parameters with no effect: if that
does as well, the parameters were off, not the physics.

Scores, per candidate:

- test NRMSE (mean over test signals) and the test residual cost in units of the noise floor,
  chi2 = sum_j RSS_j / sigma_j^2, where sigma_j is the sensor noise of signal j estimated from the
  data (:func:`noise_floor`);
- an information criterion that charges for the extra parameters: BIC on the train residuals,
  BIC = n_eff ln(RSS / n) + k ln(n_eff), with n_eff = n / tau the number of independent samples
  (tau the residual correlation time in samples, since the residuals of a wrong model are not white).

The ranking is by the typical error over the train and test runs (the geometric mean over signals
of each one's MSE in noise variances, :class:`Scores`, :func:`rank_key`) plus the BIC's charge for
the effect's own parameter; the verdict (:func:`verdict`) says "no missing effect" unless the best effect removes a clear share of
the current model's test error above the noise floor (see :data:`MIN_EXCESS_DROP`) and half that
share of the parameters-only refit's, at a size that is not negligible (:data:`NEGLIGIBLE`).

The refits of effects are staged re-identifications from the start values (the twin's, by
default), so a bias that the missing effect put into the model under test is undone, and a
polish of the model under test with the effect added; the better on train is kept. The
parameters-only candidate gets the same two refits without an effect, so what a
re-identification alone gains is not credited to an effect.

Closed-loop records are left out of the fits and scores: with friction or backlash an unstable
equilibrium held by feedback ends in a limit cycle whose phase no model reproduces sample by
sample, so their residual measures chaos, not the effect (``compare`` still shows them).

Refits run in a process pool (2 workers, each simulating on one thread), progress on stderr.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from identification.compare import (
    HeldOutNRMSE,
    estimated_predictions,
    held_out_nrmse,
    open_loop,
    simulate_experiments,
)
from identification.experiments import Experiment
from identification.fitting import IDENTIFIABLE, FitParameter, fit, identifiable_parameter
from identification.rig_parameters import in_rotpend_form, rig_fit_parameters
from twin.effects import EFFECTS, add_effect, effect_value, effects_present
from twin.errors import DatasetError, ModelError, OptionError, ParameterError
from twin.mjwarnings import collected_warnings
from twin.parameters import read_identifiable, read_parameters, to_xml
from twin.progress import Progress, say

PARAMETERS_ONLY = "parameters_only"
REFERENCE = "km"  # the combination a full refit holds (identification.staged.identify's default reference)
MIN_EXCESS_DROP = 0.3
"""An effect is reported missing only if it removes at least 30% of the current model's test error
above the noise floor (Scores.excess, the typical test MSE less 1, in noise variances) and half
that share of the parameters-only refit's. A refit of a correct model's k parameters moves the
excess by O(k / n), so a 30% drop of an excess of several noise variances is not chance; the
parameters-only refit is a re-identification from the same two starts and can remove some error
itself, and with two effects missing one of them alone removes about a third (demo data: the
backlash 34% of the current model's excess, 26% of the parameters-only refit's)."""
MIN_EXCESS = 2.0
"""Below an excess of 2 (test MSE < 3 noise variances) the residual is at the noise floor: with each
run's initial state estimated (:func:`_predict`) a correct model scores an excess near 0 (4 of ~1600
residuals a run fitted), and a test run's own chaos after a swing-up adds a little more."""
PROBES = (0.15, 0.5, 0.85)  # screening sizes, as fractions of each effect's log typical range
GRID = 5  # start values tried over each effect's typical range before the refit


@dataclass(frozen=True)
class Candidate:
    """An effect on a joint/actuator (``effect`` = PARAMETERS_ONLY for the no-effect refit), with the
    identifiable parameters refitted with it."""

    effect: str
    joint: str
    interacts: tuple[str, ...]
    typical: tuple[float, float] | None = None
    """(low, high) plausible size on the model the candidate was made for (candidates_for,
    on_model); None: the shipped rig's range (twin.effects.Effect.typical_range)."""

    def __post_init__(self) -> None:
        if self.effect != PARAMETERS_ONLY and self.effect not in EFFECTS:
            raise ModelError(f"candidate: unknown effect {self.effect!r}")

    def size_range(self) -> tuple[float, float]:
        """(low, high) plausible size of the effect (see ``typical``)."""
        if self.typical is not None:
            return self.typical
        return EFFECTS[self.effect].typical_range(self.joint)

    def on_model(self, spec: mujoco.MjSpec) -> Candidate:
        """This candidate with its plausible size range read from ``spec``'s rig (unchanged if it
        has one, or is the parameters-only candidate)."""
        if self.effect == PARAMETERS_ONLY or self.typical is not None:
            return self
        return replace(self, typical=EFFECTS[self.effect].typical_range(self.joint, spec))

    @property
    def label(self) -> str:
        return self.effect if self.effect == PARAMETERS_ONLY else f"{self.effect}@{self.joint}"

    @property
    def n_extra(self) -> int:
        """Parameters this candidate adds to the model (the effect's size; 0 for parameters only)."""
        return 0 if self.effect == PARAMETERS_ONLY else 1


def _interacts(effect: str, joint: str, available: set[str]) -> tuple[str, ...]:
    """The effect's interacting parameters that belong to ``joint`` (digit-matched names: b2 for
    theta2), the motor's for actuator effects; all of them for names without a digit."""
    out = []
    digit = joint[-1] if joint and joint[-1].isdigit() else None
    for p in EFFECTS[effect].interacts:
        if effect == "backlash" and p.startswith("P"):
            # the backlash model moves rotor inertia itself; refitting P1 with the gap lets inertia
            # trade against play (seen: gap right, P1 -30%, test error 60x the truth's)
            continue
        if p not in available:
            continue
        if digit is None or not p[-1].isdigit() or p[-1] == digit:
            out.append(p)
    return tuple(out)


def candidates_for(spec: mujoco.MjSpec, *, effects: Sequence[str] | None = None) -> list[Candidate]:
    """Every (effect, joint) the library allows on ``spec`` not already present, plus parameters-only.

    An effect that contains or is contained in one already on the joint (static and dry friction)
    is not a candidate there: the model has its Coulomb level already.

    ``effects`` restricts the effect names. Joints/actuators come from each effect's list,
    intersected with the model's own names.
    """
    names = list(EFFECTS) if effects is None else list(effects)
    joints = {j.name for j in spec.joints}
    actuators = {a.name for a in spec.actuators}
    try:
        available = set(read_identifiable(spec).as_dict())
    except (ModelError, ValueError):
        available = set()
    out = []
    union: list[str] = []
    for name in names:
        if name not in EFFECTS:
            raise ModelError(f"unknown effect {name!r}: known are {', '.join(EFFECTS)}")
        effect = EFFECTS[name]
        pool = actuators if effect.target == "actuator" else joints
        for where in effect.joints_on(spec):
            if where not in pool or effect_value(spec, name, joint=where) != 0:
                continue
            nested = [n for n, j, _ in effects_present(spec)
                      if j == where and (EFFECTS[n].generalizes == name or effect.generalizes == n)]  # fmt: skip
            if nested:  # dry friction on a joint with static friction (or the reverse): one Coulomb level, not two
                continue
            inter = _interacts(name, where, available)
            out.append(Candidate(name, where, inter, effect.typical_range(where, spec)))
            union.extend(p for p in inter if p not in union)
    out.insert(0, Candidate(PARAMETERS_ONLY, "", tuple(union)))
    return out


# -- noise floor and costs ------------------------------------------------------------------------
def noise_floor(experiments: Sequence[Experiment]) -> dict[str, float]:
    """Sensor noise standard deviation (rad) per output joint, from the data alone.

    Third differences of a smooth motion sampled at 5 ms are far below the noise (jerk h^3 ~ 1e-4
    rad), while white noise gives var(diff3) = 20 sigma^2; a median absolute deviation makes the
    estimate robust to the few samples at impacts. Quantization adds its lsb^2/12, as it should.
    """
    pooled: dict[str, list[np.ndarray]] = {}
    for exp in experiments:
        for name in exp.free_outputs:
            d3 = np.diff(exp.y[:, exp.outputs.index(name)], n=3)
            pooled.setdefault(name, []).append(d3)
    out = {}
    for name, parts in pooled.items():
        d3 = np.concatenate(parts)
        mad = float(np.median(np.abs(d3 - np.median(d3))))
        sigma = 1.4826 * mad / math.sqrt(20.0)
        if sigma == 0:
            sigma = float(np.std(d3)) / math.sqrt(20.0)
        out[name] = max(sigma, 1e-9)
    return out


def _signal_rss(
    experiments: Sequence[Experiment], predictions: Sequence[np.ndarray]
) -> list[tuple[str, float, int, float]]:
    """(joint, RSS, n, NRMSE) per experiment and free signal."""
    out = []
    for exp, pred in zip(experiments, predictions, strict=True):
        for name in exp.free_outputs:
            col = exp.outputs.index(name)
            r = exp.y[:, col] - pred[:, col]
            if not np.all(np.isfinite(r)):
                r = np.where(np.isfinite(r), r, 10.0)
            scale = float(np.linalg.norm(exp.y[:, col] - exp.y[:, col].mean()))
            nr = float(np.linalg.norm(r)) / scale if scale > 0 else float("nan")
            out.append((name, float(r @ r), len(r), nr))
    return out


def _correlation_time(experiments: Sequence[Experiment], predictions: Sequence[np.ndarray]) -> float:
    """Integrated autocorrelation time (samples) of the pooled residuals, at least 1."""
    taus = []
    for exp, pred in zip(experiments, predictions, strict=True):
        for name in exp.free_outputs:
            col = exp.outputs.index(name)
            r = exp.y[:, col] - pred[:, col]
            r = r - r.mean()
            v = float(r @ r)
            if v == 0 or len(r) < 60 or not math.isfinite(v):
                continue
            lags = min(200, len(r) // 4)
            acf = np.array([float(r[k:] @ r[: len(r) - k]) / v for k in range(1, lags)])
            cut = np.flatnonzero(acf < 0.05)
            acf = acf[: cut[0]] if len(cut) else acf
            taus.append(1.0 + 2.0 * float(acf.sum()))
    return max(1.0, float(np.median(taus))) if taus else 1.0


@dataclass(frozen=True)
class Scores:
    """Cost of a model on a set of runs: chi2 (RSS over the noise floor, summed), n samples,
    mean NRMSE over signals, the per-signal NRMSE keyed by (experiment, joint), and ``typical``:
    the geometric mean over signals of each signal's MSE in noise variances.

    The ranking and the verdict use ``typical``, not chi2: a run that swings up over the top is
    chaotic, and a sum of squares is decided by it (demo data, initial states estimated: the true
    plant scores 1.0 noise variances on 8 of 9 test runs and 36 on the swing-up; a backlash refit
    lowered every one of the 9 runs of the model under test, its sum by only 30%). The geometric
    mean counts each run once, so an effect is judged by how many runs it explains."""

    chi2: float
    n: int
    mean_nrmse: float
    nrmse: dict[tuple[str, str], float] = field(repr=False)
    typical: float
    rss: float = 0.0

    def __post_init__(self) -> None:
        if not self.typical > 0:
            raise ValueError(f"Scores: typical MSE/noise {self.typical!r} must be > 0")

    @property
    def excess(self) -> float:
        """typical - 1: the typical mean squared error above the noise floor, in noise variances."""
        return self.typical - 1.0


def score(
    experiments: Sequence[Experiment], predictions: Sequence[np.ndarray], floor: dict[str, float]
) -> Scores:
    """Scores of predictions against experiments with the per-joint noise floor ``floor``."""
    chi2, n, rss, nrmses, mses = 0.0, 0, 0.0, {}, []
    k = 0
    per = _signal_rss(experiments, predictions)
    for exp in experiments:
        for _ in exp.free_outputs:
            joint, r2, m, nr = per[k]
            k += 1
            c = r2 / floor.get(joint, 1.0) ** 2
            chi2 += c
            rss += r2
            n += m
            nrmses[(exp.name, joint)] = nr
            mses.append(c / m)
    vals = [v for v in nrmses.values() if math.isfinite(v)]
    return Scores(
        chi2=chi2, n=n, mean_nrmse=float(np.mean(vals)) if vals else float("nan"), nrmse=nrmses, rss=rss,
        typical=_geometric_mean(np.array(mses)) if mses else 1.0,
    )


def _geometric_mean(mse: np.ndarray) -> float:
    """Geometric mean of per-signal MSEs in noise variances (Scores.typical), floored at 1e-12."""
    return float(np.exp(np.mean(np.log(np.maximum(mse, 1e-12)))))


# -- one candidate --------------------------------------------------------------------------------
@dataclass(frozen=True)
class CandidateResult:
    """A refitted candidate: fitted effect size (its unit) with standard error, the interacting
    parameters' values, train/test scores, train BIC, the refitted model as MJCF text."""

    candidate: Candidate
    value: float
    stderr: float
    parameters: dict[str, float]
    train: Scores
    test: Scores
    bic: float
    xml: str = field(repr=False)
    seconds: float = 0.0
    message: str = ""
    start: str = ""  # which of STARTS the kept refit came from ("" for a refit without starts)

    @property
    def label(self) -> str:
        return self.candidate.label


def _effect_parameter(
    effect: str, joint: str, start: float, *, name: str | None = None, typical: tuple[float, float] | None = None
) -> FitParameter:
    """The effect's size as a fit parameter, bounded around its plausible range ``typical``
    (None: the shipped rig's)."""
    card = EFFECTS[effect]
    name = name or effect
    lo, hi = typical if typical is not None else card.typical_range(joint)
    if card.signed:
        bound = 10.0 * hi
        return FitParameter(
            name=name,
            value=min(max(start, -bound), bound),
            lower=-bound,
            upper=bound,
            scale=hi,
            unit=card.unit,
            apply=lambda s, v, e=effect, j=joint: add_effect(s, e, v, joint=j),
        )
    lower = lo / 20.0  # strictly positive: value 0 removes the effect and changes the model's structure
    return FitParameter(
        name=name,
        value=min(max(start, lower), 10.0 * hi),
        lower=lower,
        upper=10.0 * hi,
        scale=math.sqrt(lo * hi),
        unit=card.unit,
        apply=lambda s, v, e=effect, j=joint: add_effect(s, e, v, joint=j),
    )


def _simulate(spec: mujoco.MjSpec, experiments: Sequence[Experiment], nthread: int) -> list[np.ndarray]:
    """The runs from rest on ``spec``, for the size searches: a size whose simulation diverges
    scores NaN and is passed over, so MuJoCo's warning about it is collected, not printed."""
    with collected_warnings():
        return simulate_experiments(spec, experiments, initial=None, nthread=nthread)


def _predict(spec: mujoco.MjSpec, experiments: Sequence[Experiment], nthread: int) -> list[np.ndarray]:
    """Predictions of ``experiments`` (open loop) from initial states estimated on the runs
    themselves (identification.compare.estimated_predictions): 4 numbers for ~1600 readings a
    run. From the raw first reading instead, its one-sigma noise grows through a swing-up into a
    late error that no model parameter causes, and a few such runs decide a test sum of squares
    (seen on the demo data: the ranking put the motor delay ahead of the backlash that fitted
    train 2x better)."""
    return estimated_predictions(spec, experiments, nthread=nthread)


def _open_loop(experiments: Sequence[Experiment]) -> list[Experiment]:
    return open_loop(experiments)


def _grid_start(
    spec: mujoco.MjSpec,
    candidate: Candidate,
    train: Sequence[Experiment],
    floor: dict[str, float],
    nthread: int,
) -> float:
    """Best of GRID log-spaced sizes over the effect's typical range (signed effects: both signs)."""
    card = EFFECTS[candidate.effect]
    lo, hi = candidate.size_range()
    values = list(np.geomspace(lo, hi, GRID))
    if card.signed:
        values = values + [-v for v in values]
    best, best_cost = values[0], math.inf
    for v in values:
        s = spec.copy()
        add_effect(s, candidate.effect, float(v), joint=candidate.joint)
        try:
            cost = score(train, _simulate(s, train, nthread), floor).chi2
        except (ModelError, ValueError):
            continue
        if cost < best_cost:
            best, best_cost = float(v), cost
    return best


def _golden(
    spec: mujoco.MjSpec,
    candidate: Candidate,
    train: Sequence[Experiment],
    floor: dict[str, float],
    nthread: int,
    start: float,
    *,
    evaluations: int = 8,
) -> float:
    """Golden-section search of the effect's size alone over [start/2, 2 start] (log scale).

    Effects with hard switches (backlash limits, stiction, dead bands) make the train cost rough
    at the scale of a finite-difference step, so the least-squares polish that follows needs a
    start already near the minimum: 8 evaluations shrink the bracket to +-3%.
    """

    def cost(log_v: float) -> float:
        s = spec.copy()
        add_effect(s, candidate.effect, float(math.exp(log_v)), joint=candidate.joint)
        return score(train, _simulate(s, train, nthread), floor).chi2

    a, b = math.log(start / 2.0), math.log(start * 2.0)
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = cost(c), cost(d)
    for _ in range(evaluations - 2):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = cost(c)
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = cost(d)
    return float(math.exp(c if fc < fd else d))


def start_combinations(spec: mujoco.MjSpec, start: mujoco.MjSpec | None) -> mujoco.MjSpec:
    """Copy of ``spec`` (its structure and effects) with the identifiable combinations of ``start``
    (None: ``spec``'s own), the reference km kept at ``spec``'s value. Combinations are compared
    with any backlash gap closed (identification.staged.gap_closed), as a fit of a rigid drive
    sees them."""
    from identification.fitting import write_identifiable
    from identification.staged import gap_closed

    if start is None:
        return spec.copy()
    out = gap_closed(spec).copy()
    combos = replace(read_identifiable(gap_closed(start)), km=read_identifiable(out).km)
    write_identifiable(out, combos, read_parameters(out))
    for name, joint, value in effects_present(spec):
        if name == "backlash":
            add_effect(out, name, value, joint=joint)
    return out


STARTS = ("staged refit from the start values", "polish from the model under test")
REUSED = "the staged refit reused from the refit that made the model under test"


def _kept_note(how: str, typical: float, other: float | None) -> str:
    if other is None:
        return f"{how} (typical train MSE/noise {typical:.4g})"
    return f"kept the {how} (typical train MSE/noise {typical:.4g} against {other:.4g})"


def keep_better(tries: Sequence[CandidateResult | str]) -> CandidateResult:
    """One candidate's refits from the :data:`STARTS` (or the note of a start that failed, a str):
    the one with the lower typical train error, its message saying which, seconds summed."""
    done = [t for t in tries if isinstance(t, CandidateResult)]
    failed = [t for t in tries if isinstance(t, str)]
    if not done:
        raise ParameterError("; ".join(failed))
    best = min(done, key=lambda r: r.train.typical)
    others = [r.train.typical for r in done if r is not best]
    notes = [*failed, *(REUSED for r in done if r.message == REUSED),
             _kept_note(best.start, best.train.typical, others[0] if others else None)]  # fmt: skip
    return replace(best, seconds=sum(r.seconds for r in done), message="; ".join(notes))


def refit_candidate(
    spec: mujoco.MjSpec,
    candidate: Candidate,
    train: Sequence[Experiment],
    test: Sequence[Experiment],
    *,
    floor: dict[str, float],
    max_nfev: int = 8,
    nthread: int = 1,
    start_value: float | None = None,
    full: bool = False,
    start: mujoco.MjSpec | None = None,
    polish: int = 0,
    starts: Sequence[str] = STARTS,
) -> CandidateResult:
    """Add ``candidate`` to a copy of ``spec``, refit it on ``train`` (open-loop runs), score on
    ``train`` and ``test`` (each run from its estimated initial state, :func:`_predict`).

    ``full=False``: the effect's size and the identifiable parameters it interacts with, from
    ``spec``'s values, initial states not estimated (cheap; it cannot undo a bias elsewhere).

    ``full=True``: the staged identification (identification.staged.identify, initial states
    estimated) is re-run with the candidate added, stages 1-3 (free swings, motor steps,
    unconstrained runs; then ``polish`` iterations of stage 4, all combinations together), fitting every
    combination (the reference held) and the size of every effect in the model. It starts from the
    combinations of ``start`` (e.g. the twin's prior values; None: ``spec``'s own), not from
    ``spec``'s: a model identified without the effect is biased by its absence (with backlash hidden
    the nominal fit had P1 2x, g1 0.3x, tau_e 0.4x) and a refit from there stays in that basin (seen:
    the backlash gap ran to its lower bound), while the stages from a neutral start decouple the
    parameters again. A second refit polishes ``spec`` with the effect added (``polish``
    iterations, or ``max_nfev`` if 0); the one with the lower typical train error is kept. The
    parameters-only candidate gets the same two refits with no effect added. ``starts`` picks
    among :data:`STARTS` (a process pool runs the two as separate tasks, :func:`keep_better`)."""
    import time

    t0 = time.perf_counter()
    candidate = candidate.on_model(spec)
    effect = candidate.effect != PARAMETERS_ONLY
    rotpend = in_rotpend_form(spec)  # otherwise the chain's physical parameters under their priors
    base = start_combinations(spec, start) if full and rotpend else spec.copy()
    prior = read_parameters(base) if rotpend else None
    ident = read_identifiable(base).as_dict() if rotpend else {}
    params: list[FitParameter] = []
    unknown = [s for s in starts if s not in STARTS] if full else []
    if unknown or (full and not starts):
        raise OptionError(f"refit starts {list(starts)!r}: choose from {', '.join(STARTS)}")
    searched = not full or STARTS[0] in starts or start_value is None  # the size search is for the start values
    if candidate.effect != PARAMETERS_ONLY:
        value0 = (
            start_value
            if start_value is not None
            else _grid_start(base, candidate, _open_loop(train), floor, nthread)
        )
        if searched and not EFFECTS[candidate.effect].signed:
            value0 = _golden(base, candidate, _open_loop(train), floor, nthread, value0)
        add_effect(base, candidate.effect, value0, joint=candidate.joint)
        params.append(_effect_parameter(candidate.effect, candidate.joint, value0, typical=candidate.size_range()))
    for p in candidate.interacts if rotpend else ():
        v = ident[p]
        if v <= 0:
            continue
        params.append(
            identifiable_parameter(p, v, prior=prior, span=3.0, lower=0.0 if p in ("b1", "b2") else None)  # type: ignore[arg-type]
        )
    rig = [] if rotpend else rig_fit_parameters(base)  # after the effect: the model under test with it
    params += rig
    fit_runs = _open_loop(train)
    message = ""
    if full:
        from identification.staged import identify

        def polished(start_spec: mujoco.MjSpec, iterations: int):
            return identify(start_spec, fit_runs, initialize=False, groups=("polish",), mirror=False,
                            max_nfev=iterations, nthread=nthread, quiet=True, tables=False,
                            fresh_intervals=False)  # fmt: skip

        here = spec.copy()  # the second start: the model under test (with the effect added)
        if effect:
            add_effect(here, candidate.effect, start_value if start_value is not None else value0,
                       joint=candidate.joint)  # fmt: skip
        # the same two starts for parameters only: a re-identification is not an effect's gain
        tries, notes = [], []
        if STARTS[0] in starts:
            try:
                groups = ("swing", "step", "free", "polish") if polish else ("swing", "step", "free")
                tries.append((STARTS[0], identify(base, fit_runs, initialize=False, groups=groups, mirror=False,
                                                  max_nfev=max_nfev, polish_nfev=polish, nthread=nthread, quiet=True,
                                                  tables=False, stage_intervals=False,
                                                  fresh_intervals=False)))  # fmt: skip
            except ParameterError as err:  # a stage's coordinates left the physical region (g1 = G - g2 < 0)
                notes.append(f"{STARTS[0]} failed ({err})")
        if STARTS[1] in starts:
            try:
                tries.append((STARTS[1], polished(here, polish or max_nfev)))
            except ParameterError as err:
                notes.append(f"{STARTS[1]} failed ({err})")
        if not tries:
            raise ParameterError(f"{candidate.label}: " + "; ".join(notes))
        # the start whose refit fits the train runs better; only the one kept is scored on test
        preds = [_train_predictions(r, train, nthread) for _, r in tries]
        typicals = [score(train, p, floor).typical for p in preds]
        k_best = int(np.argmin(typicals))
        how, res = tries[k_best]
        best = _from_identify(res, candidate, train, test, floor=floor, nthread=nthread, seconds=0.0,
                              train_pred=preds[k_best])
        notes.append(_kept_note(how, typicals[k_best], typicals[1 - k_best] if len(tries) > 1 else None))
        return replace(best, seconds=time.perf_counter() - t0, message="; ".join(notes), start=how)
    if params:
        weights = {j: 1.0 / s for j, s in floor.items()}
        result = fit(
            base,
            fit_runs,
            params,
            estimate_initial=False,
            weights=weights,
            max_nfev=max_nfev,
            nthread=nthread,
        )
        fitted = result.spec
        values, stderr = dict(result.values), dict(result.stderr)
        message = result.message
    else:
        fitted, values, stderr = base, {}, {}
    return _scored(fitted, candidate, train, test, floor=floor, nthread=nthread, k=len(params),
                   value=values.get(candidate.effect, 0.0), stderr=stderr.get(candidate.effect, float("nan")),
                   parameters={p: float(values[p]) for p in (candidate.interacts if rotpend else [q.name for q in rig]) if p in values},
                   seconds=time.perf_counter() - t0, message=message)  # fmt: skip


def _scored(fitted: mujoco.MjSpec, candidate: Candidate, train: Sequence[Experiment], test: Sequence[Experiment],
            *, floor: dict[str, float], nthread: int, k: int, value: float, stderr: float,
            parameters: dict[str, float], seconds: float, message: str,
            train_pred: list[np.ndarray] | None = None) -> CandidateResult:  # fmt: skip
    """A CandidateResult for ``fitted``: train and test scores and the train BIC with k parameters
    (``train_pred``: the train runs' predictions if the refit already made them, else :func:`_predict`)."""
    if train_pred is None:
        train_pred = _predict(fitted, train, nthread)
    train_scores = score(train, train_pred, floor)
    test_scores = score(test, _predict(fitted, test, nthread), floor)
    tau = _correlation_time(train, train_pred)
    n_eff = max(train_scores.n / tau, 1.0)
    bic = n_eff * math.log(max(train_scores.rss, 1e-300) / train_scores.n) + k * math.log(n_eff)
    return CandidateResult(
        candidate=candidate,
        value=float(value),
        stderr=float(stderr),
        parameters=parameters,
        train=train_scores,
        test=test_scores,
        bic=bic,
        xml=to_xml(fitted),
        seconds=seconds,
        message=message,
    )


def _nested_pair(results: Sequence[CandidateResult]) -> tuple[CandidateResult, CandidateResult] | None:
    """The best non-negligible effect and the refitted effect it contains or is contained in on the
    same joint (twin.effects.Effect.generalizes), if both are there: they carry the same parameter
    charge, so only converged fits can tell them apart."""
    effects = [r for r in results if r.candidate.effect != PARAMETERS_ONLY and not negligible(r)]
    if not effects:
        return None
    best = effects[0]
    for r in effects[1:]:
        if r.candidate.joint != best.candidate.joint:
            continue
        a, b = EFFECTS[best.candidate.effect], EFFECTS[r.candidate.effect]
        if a.generalizes == b.name or b.generalizes == a.name:
            return best, r
    return None


def _runoff(pair: tuple[CandidateResult, CandidateResult]) -> tuple[CandidateResult, ...]:
    """The refits of a nested pair (:func:`_nested_pair`) to polish further: both, unless the
    simpler effect already fits the train and the test runs at least as well as the general one,
    then the simpler one alone. The general one contains it, so it has not converged, and the
    verdict keeps the simpler unless the general one fits train better and test clearly better
    (:data:`OCCAM`): polishing the general one further only matters when it is the truth, which a
    converged fit shows by leading (seen on the demo data, round 2: dry friction on theta2 train
    1.75, test NRMSE 0.0290 against static friction's 6.75, 0.0423; after 8 more iterations each
    0.0289 against 0.0370, the same verdict). The simpler one is still polished: it is the model
    the next round starts from, and one left 8 iterations short made a final round "find" a
    quadratic drag of 1.4 standard errors from zero (seed 31, dry friction + backlash)."""
    a, b = pair
    general, simpler = (a, b) if EFFECTS[a.candidate.effect].generalizes == b.candidate.effect else (b, a)
    if simpler.train.typical <= general.train.typical and simpler.test.typical <= general.test.typical:
        return (simpler,)
    return pair


def _continue_polish(args: tuple, nthread: int = 1) -> CandidateResult:
    """A candidate's refit continued by ``max_nfev`` iterations of the polish stage, rescored."""
    import time

    from identification.staged import identify

    result, train, test, floor, max_nfev = args
    t0 = time.perf_counter()
    c = result.candidate
    spec = mujoco.MjSpec.from_string(result.xml)
    try:
        res = identify(spec, _open_loop(train), initialize=False, groups=("polish",), mirror=False,
                       max_nfev=max_nfev, nthread=nthread, quiet=True, tables=False,
                       fresh_intervals=False)  # fmt: skip
    except ParameterError:
        return result
    return _from_identify(res, c, train, test, floor=floor, nthread=nthread,
                          seconds=result.seconds + time.perf_counter() - t0)  # fmt: skip


def _train_predictions(res, train: Sequence[Experiment], nthread: int) -> list[np.ndarray]:
    """The train runs' predictions of a staged refit's last stage, if it fitted all of them (the
    polish does): their initial states were estimated there with the parameters, which is what
    :func:`_predict` would do again on the fitted model. Otherwise :func:`_predict`."""
    last = res.stages[-1] if res.stages else None
    if last is not None and last.experiments == tuple(e.name for e in train):
        return list(last.fit.predictions)
    return _predict(res.spec, train, nthread)


def _from_identify(res, candidate: Candidate, train: Sequence[Experiment], test: Sequence[Experiment], *,
                   floor: dict[str, float], nthread: int, seconds: float, message: str = "",
                   train_pred: list[np.ndarray] | None = None) -> CandidateResult:  # fmt: skip
    """The CandidateResult of a staged refit (identification.staged.IdentifyResult ``res``): the
    effect's size and standard error from the last stage that fitted it, every combination
    (``train_pred``: :func:`_train_predictions` if already made)."""
    fitted = res.spec
    rotpend = in_rotpend_form(fitted)  # otherwise identification.staged.identify_rig's physical parameters
    values = dict(read_identifiable(fitted).as_dict()) if rotpend else {
        n: v for n, v in res.stages[-1].fit.values.items() if n.split("@")[0] not in EFFECTS}  # fmt: skip
    value, stderr = 0.0, float("nan")
    if candidate.effect != PARAMETERS_ONLY:
        label = f"{candidate.effect}@{candidate.joint}"
        value = effect_value(fitted, candidate.effect, joint=candidate.joint)
        fitted_in = [st.fit for st in res.stages if label in st.fit.stderr]
        stderr = fitted_in[-1].stderr[label] if fitted_in else float("nan")
    refitted = Candidate(candidate.effect, candidate.joint,
                         tuple(n for n in (IDENTIFIABLE if rotpend else values)
                               if n in values and n != REFERENCE), candidate.typical)  # fmt: skip
    return _scored(fitted, refitted, train, test, floor=floor, nthread=nthread,
                   k=len({n for st in res.stages for n in st.fit.names}), value=value, stderr=stderr,
                   parameters={p: float(values[p]) for p in refitted.interacts},
                   seconds=seconds, message="; ".join(m for m in (message, res.stages[-1].fit.message) if m),
                   train_pred=train_pred if train_pred is not None else _train_predictions(res, train, nthread))  # fmt: skip


def _worker(args: tuple, nthread: int = 1) -> CandidateResult | str:
    """One refit (in a pool process: one simulation thread); a start that fails gives its note."""
    xml, candidate, train, test, floor, max_nfev, value, full, start_xml, polish, starts = args
    spec = mujoco.MjSpec.from_string(xml)
    start = mujoco.MjSpec.from_string(start_xml) if start_xml is not None else None
    try:
        return refit_candidate(spec, candidate, train, test, floor=floor, max_nfev=max_nfev, nthread=nthread,
                               start_value=value, full=full, start=start, polish=polish, starts=starts)  # fmt: skip
    except ParameterError as err:
        if not full:
            raise
        return str(err)


# -- all candidates -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Screen:
    """One-step Gauss-Newton screen of a candidate from the current model (train runs, open loop):
    the effect's size and its interacting parameters' steps that minimize the linearized train
    chi2, and the typical train MSE/noise there (Scores.typical; predicted, not simulated)."""

    candidate: Candidate
    value: float
    predicted: float
    probe: float
    current: float = math.nan  # the current model's typical train MSE/noise on the same residual
    # what the same step reaches with the parameters alone, when every screen moves the same ones
    # (screen_candidates ``parameters``); NaN when each moves its own interacting parameters
    baseline: float = math.nan

    @property
    def gain(self) -> float:
        """How much the screen predicts the effect lowers the typical train error: below the
        parameters' own step if every screen moves the same parameters, else below the current model."""
        return (self.baseline if math.isfinite(self.baseline) else self.current) - self.predicted


@dataclass(frozen=True)
class Ranking:
    """Refitted candidates best first, every candidate's screen, the current model's test scores,
    the noise floor, and the verdict."""

    results: tuple[CandidateResult, ...]
    screens: tuple[Screen, ...]
    current_test: Scores
    floor: dict[str, float]
    verdict: str
    missing: CandidateResult | None
    # each refitted candidate's refit from STARTS[0] by label, kept or not (for the next round's
    # evaluate_candidates ``staged_parameters_only``)
    staged: dict[str, CandidateResult] = field(default_factory=dict, repr=False)
    seconds: float = 0.0
    not_refitted: str = ""  # why no candidate was refitted, if none was on purpose
    widened: int = 0  # candidates refitted beyond the screen's choice because none explained the error

    @property
    def best(self) -> CandidateResult:
        return self.results[0]

    def result(self, label: str) -> CandidateResult:
        for r in self.results:
            if r.label == label:
                return r
        raise KeyError(label)


def rank_key(result: CandidateResult) -> float:
    """ln of the typical MSE over every open-loop run, train and test (Scores.typical pooled by
    signal count), plus the BIC's charge for the effect's own parameter in the same units,
    k ln(n) / n.

    Ranking on the 9 test runs alone put a motor delay ahead of the backlash that was hidden in
    each of four demo runs (scores from rest or from estimated states, sums or typical), while
    the backlash fitted the 20 train runs 1.5-2x better with the same parameter count: with a
    second effect still missing, a few test runs decide. Every
    effect carries one parameter, so pooling costs no overfitting guard; the verdict then asks the
    best one to lower the *test* error clearly (:data:`MIN_EXCESS_DROP`)."""
    a, b = len(result.train.nrmse), len(result.test.nrmse)
    pooled = (a * math.log(max(result.train.typical, 1e-12)) + b * math.log(max(result.test.typical, 1e-12))) / max(a + b, 1)
    n = max(result.train.n + result.test.n, 2)
    return pooled + result.candidate.n_extra * math.log(n) / n


NEGLIGIBLE = 0.5
"""An effect refitted to less than half the low end of its plausible range (EffectCard.typical) is
negligible: whatever it gains comes from the other parameters the refit moved (a full refit
re-identifies them all), not from the effect."""


def negligible(result: CandidateResult) -> bool:
    """Whether a refitted effect's size is below NEGLIGIBLE x its typical range's low end."""
    if result.candidate.effect == PARAMETERS_ONLY:
        return False
    lo, _ = result.candidate.size_range()
    return abs(result.value) < NEGLIGIBLE * lo


OCCAM = 0.5
"""A general effect is preferred to a simpler one it contains (twin.effects.Effect.generalizes) on
the same joint only if it fits the train runs better too and its test error above the noise floor
is lower by more than this share of its own. The two carry the same parameter charge, and the
test score of a few chaotic runs scatters: on the demo data, after a runoff of 8 more polish
iterations each, static friction had test excess 9.6 against dry friction's 25.6 but train
excess 47.2 against 38.4 (its Coulomb level Fs/2 = 4.78e-4 N m, dry friction 5.14e-4, the hidden
Coulomb friction 4.79e-4 in the model's scale); runs differing only in the backlash start put
either ahead on test."""


def _simplest_alike(best: CandidateResult, effects: Sequence[CandidateResult]) -> CandidateResult:
    """``best``, or the simpler effect it generalizes on the same joint unless ``best`` fits
    clearly better (:data:`OCCAM`)."""
    simpler = EFFECTS[best.candidate.effect].generalizes
    bound = (1.0 + OCCAM) * max(best.test.excess, 0.0)
    for r in effects:
        if (r.candidate.effect, r.candidate.joint) != (simpler, best.candidate.joint):
            continue
        if max(r.test.excess, 0.0) <= bound or r.train.typical <= best.train.typical:
            return _simplest_alike(r, effects)
    return best


def verdict(
    results: Sequence[CandidateResult], current_test: Scores, *, negligible_as_parameters: bool = False
) -> tuple[str, CandidateResult | None]:
    """The plain-language answer and the missing effect (None when there is none), see module doc.

    The best effect must beat the parameters-only refit; with ``negligible_as_parameters`` also
    every refit whose effect came out negligible, which is a parameters-only refit along another
    path (:data:`NEGLIGIBLE`). evaluate_candidates asks for that when it widened the refits to
    every screened candidate: among a dozen refits one effect beats the single parameters-only
    refit by chance (seen: seed 31 after both hidden effects were found, armature on theta1 "removed
    42%" of the test excess, 4.23 noise variances against a negligible theta2 offset's 3.42)."""
    ranked = sorted(results, key=rank_key)
    params_only = next((r for r in ranked if r.candidate.effect == PARAMETERS_ONLY), None)
    tried = [r for r in ranked if r.candidate.effect != PARAMETERS_ONLY]
    effects = [r for r in tried if not negligible(r)]
    alike = [r.test for r in tried if negligible(r)] if negligible_as_parameters else []
    reference = min([current_test] + ([params_only.test] if params_only else []) + alike, key=lambda s: s.typical)
    if current_test.excess < MIN_EXCESS:
        return (
            f"No missing effect: the residual is at the noise floor (test MSE {1 + current_test.excess:.2f}x "
            "the sensor noise variance).",
            None,
        )
    if not tried:
        return "No candidate effects to try.", None
    if not effects:
        best = tried[0]
        return (
            "No missing effect: every candidate refitted to a negligible size (best: "
            f"{best.label} = {best.value:.3g} {EFFECTS[best.candidate.effect].unit}, below its plausible "
            f"{best.candidate.size_range()[0]:g}); what the refits gain "
            f"(test NRMSE {current_test.mean_nrmse:.4f} -> {best.test.mean_nrmse:.4f}) comes from the other parameters.",
            None,
        )
    best = _simplest_alike(effects[0], effects)
    cur_excess = max(current_test.excess, 0.0)
    ref_excess = max(reference.excess, 0.0)
    best_excess = max(best.test.excess, 0.0)
    if (cur_excess > 0 and best_excess <= (1.0 - MIN_EXCESS_DROP) * cur_excess
            and best_excess <= (1.0 - MIN_EXCESS_DROP / 2) * ref_excess):  # fmt: skip
        drop = 1.0 - best_excess / cur_excess
        return (
            f"Missing effect: {EFFECTS[best.candidate.effect].title} on {best.candidate.joint}, "
            f"size {best.value:.4g} {EFFECTS[best.candidate.effect].unit}; it removes {100 * drop:.0f}% of the "
            f"test error above the noise floor (test NRMSE {current_test.mean_nrmse:.4f} -> {best.test.mean_nrmse:.4f})"
            + (f"; preferred to {effects[0].label} (test NRMSE {effects[0].test.mean_nrmse:.4f}), which contains it "
               "and does not fit clearly better." if best is not effects[0] else "."),
            best,
        )
    if _parameters_explain(params_only, current_test):
        return (
            "No missing effect: the parameters were off (refitting them without any effect does as well as "
            f"any effect: test NRMSE {current_test.mean_nrmse:.4f} -> {params_only.test.mean_nrmse:.4f}).",
            None,
        )
    return (
        "No missing effect found in the library: no candidate removes a clear share of the error "
        f"(best: {best.label}, test NRMSE {current_test.mean_nrmse:.4f} -> {best.test.mean_nrmse:.4f}); "
        "look at the residual tests for a term outside the library.",
        None,
    )


def _unexplained(results: Sequence[CandidateResult], current_test: Scores) -> bool:
    """Whether refits leave the error unexplained: no missing effect found, the model under test
    above the noise floor, and the parameters-only refit not explaining it either (the verdict
    would say the library has nothing, or that every effect refitted negligible)."""
    _, missing = verdict(results, current_test)
    if missing is not None or current_test.excess < MIN_EXCESS:
        return False
    params_only = next((r for r in results if r.candidate.effect == PARAMETERS_ONLY), None)
    return not _parameters_explain(params_only, current_test)


def _parameters_explain(params_only: CandidateResult | None, current_test: Scores) -> bool:
    """Whether the parameters-only refit removes a clear share (MIN_EXCESS_DROP) of the current
    model's test error above the floor: the verdict "the parameters were off"."""
    return params_only is not None and params_only.test.excess < current_test.excess * (1.0 - MIN_EXCESS_DROP)


def _residual_vector(
    experiments: Sequence[Experiment], predictions: Sequence[np.ndarray], floor: dict[str, float]
) -> np.ndarray:
    parts = []
    for exp, pred in zip(experiments, predictions, strict=True):
        for name in exp.free_outputs:
            col = exp.outputs.index(name)
            r = (exp.y[:, col] - pred[:, col]) / floor.get(name, 1.0)
            parts.append(np.where(np.isfinite(r), r, 1e6))
    return np.concatenate(parts) if parts else np.zeros(0)


def screen_candidates(
    spec: mujoco.MjSpec,
    candidates: Sequence[Candidate],
    train: Sequence[Experiment],
    *,
    floor: dict[str, float],
    workers: int = 2,
    parameters: Sequence[str] | None = None,
) -> list[Screen]:
    """Screen candidates cheaply: r(theta) is linearized at the current model in each interacting
    parameter (forward difference, 1e-3 relative; ``parameters``: these combinations for every
    candidate, the parameters-only one included, instead of each candidate's ``interacts``) and,
    for the effect, by the secant to three probe
    sizes (PROBES of its log typical range, simulated in full since effects
    such as dry friction or backlash are not smooth at 0). For each probe the bounded linear least
    squares problem min ||r0 - J d|| (effect size >= 0 unless signed) gives a predicted residual, and
    so does each probe's own simulated residual with only the parameters linearized; the one with
    the lowest typical error (Scores.typical: each run counts once, so dry friction that explains
    the eight free swings is not outweighed by a swing-up's chaos) is kept. Costs one rollout per
    interacting parameter plus three per candidate.
    """
    from concurrent.futures import ThreadPoolExecutor

    from scipy.optimize import lsq_linear

    runs = _open_loop(train)
    candidates = [c.on_model(spec) for c in candidates]
    rig = None if in_rotpend_form(spec) else {p.name: p for p in rig_fit_parameters(spec)}
    ident = read_identifiable(spec).as_dict() if rig is None else {n: p.value for n, p in rig.items()}
    prior = read_parameters(spec) if rig is None else None
    def moved(c: Candidate) -> tuple[str, ...]:
        if rig is not None:  # another rig: its chain's parameters when the caller asks for parameters
            return tuple(rig) if parameters is not None else ()
        return tuple(parameters) if parameters is not None else c.interacts

    params = sorted({p for c in candidates for p in moved(c)})
    jobs: list[tuple[str, mujoco.MjSpec]] = [("base", spec)]
    steps = {}
    for p in params:
        s = spec.copy()
        step = 1e-3 * ident[p] if ident[p] != 0 else (1e-6 if rig is None else 1e-3 * rig[p].scale)
        if rig is None:
            identifiable_parameter(p, ident[p], prior=prior).apply(s, ident[p] + step)  # type: ignore[arg-type]
        else:
            rig[p].apply(s, ident[p] + step)
        steps[p] = step
        jobs.append((p, s))
    probes: dict[str, tuple[float, float]] = {}
    for c in candidates:
        if c.effect == PARAMETERS_ONLY:
            continue
        lo, hi = c.size_range()
        pr = tuple(float(np.exp(np.log(lo) + f * np.log(hi / lo))) for f in PROBES)
        probes[c.label] = pr
        for v in pr:
            s = spec.copy()
            try:
                add_effect(s, c.effect, v, joint=c.joint)
            except ModelError:
                continue  # the effect cannot go into this model (e.g. backlash without rotor inertia)
            jobs.append((f"{c.label}:{v!r}", s))

    def one(job: tuple[str, mujoco.MjSpec]) -> tuple[str, np.ndarray]:
        key, s = job
        try:
            return key, _residual_vector(runs, simulate_experiments(s, runs, nthread=1), floor)
        except (ModelError, ValueError):
            return key, np.array([])

    # a probe that diverges gives NaN residuals and a NaN screen: its warning is collected
    with collected_warnings(), ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        res = dict(pool.map(one, jobs))
    r0 = res["base"]
    cols = {p: (r0 - res[p]) / steps[p] for p in params if len(res[p]) == len(r0)}  # d(y_hat)/dp in r units
    bounds = np.cumsum([0] + [len(e.t) for e in runs for _ in e.free_outputs])

    def typical(r: np.ndarray) -> float:
        """Scores.typical of a residual vector in noise units (one segment per run and signal)."""
        if len(r) != bounds[-1]:
            return math.inf
        return _geometric_mean(np.add.reduceat(r * r, bounds[:-1]) / np.diff(bounds))

    def parameters_step(r: np.ndarray, names: Sequence[str]) -> float:
        """typical() after the unbounded linear least-squares step of parameters ``names``, or
        without it if that is lower: the step minimizes the sum of squares, which a swing-up's chaos
        dominates, and can raise typical() (a geometric mean over runs; seen 56.8 from 51.98). An
        effect's screen keeps "no step" too, so an effect screened to size 0 gains exactly 0."""
        if not names:
            return typical(r)
        J = np.column_stack([cols[p] for p in names])
        return min(typical(r), typical(r - J @ lsq_linear(J, r, method="bvls").x))

    out = []
    for c in candidates:
        inter = [p for p in moved(c) if p in cols]
        if c.effect == PARAMETERS_ONLY:
            out.append(Screen(c, 0.0, parameters_step(r0, inter), 0.0))
            continue
        addable = any(f"{c.label}:{v!r}" in res for v in probes[c.label])
        best = Screen(c, 0.0, typical(r0) if addable else math.inf, 0.0)
        signed = EFFECTS[c.effect].signed
        for v in probes[c.label]:
            rv = res.get(f"{c.label}:{v!r}")
            if rv is None or len(rv) != len(r0):
                continue
            col = (r0 - rv) / v
            J = np.column_stack([col] + [cols[p] for p in inter])
            lb = np.full(J.shape[1], -np.inf)
            if not signed:
                lb[0] = 0.0
            # BVLS: the exact active-set solution for these few columns. The default TRF's reflected
            # step is unbounded along a flat direction and computed inf * 0 (seen on seed 12, delay 10 ms)
            sol = lsq_linear(J, r0, bounds=(lb, np.full(J.shape[1], np.inf)), method="bvls")
            cost = typical(r0 - J @ sol.x)
            if cost < best.predicted:
                best = Screen(c, float(sol.x[0]), cost, v)
            # the probe itself, simulated in full, with only the interacting parameters linearized
            # (switching effects such as dry friction are far from linear in their size)
            cost = parameters_step(rv, inter)
            if cost < best.predicted:
                best = Screen(c, v, cost, v)
        out.append(best)
    base = typical(r0)
    shared = parameters_step(r0, [p for p in parameters if p in cols]) if parameters is not None else math.nan
    out = [replace(sc, current=base, baseline=shared) for sc in out]
    out.sort(key=lambda sc: sc.predicted)
    return out


CLOSE_GAIN = 0.5
EXTRA_REFITS = 2
"""Beyond the ``refit_top`` best screens, up to EXTRA_REFITS more are refitted whose predicted gain
is at least CLOSE_GAIN of the best one's. The screen is one linearized step from a model that the
missing effect's absence has biased; it separates candidates far apart, not ones this close. Seen:
seed 31, dry friction and backlash hidden, round 2 (backlash found): armature, sensor offset,
quadratic drag and dry friction on theta2 predicted 77.3, 78.8, 80.0 and 80.1 from 87.6, so dry
friction was fourth and not refitted; refitted, it fitted train to 2.95 noise variances, the
three others to 31 or worse."""


def to_refit(screens: Sequence[Screen], refit_top: int) -> list[Screen]:
    """The screens to refit: the ``refit_top`` best effects (screens sorted best first), the next
    ones that the screen cannot tell from the best (:data:`CLOSE_GAIN`), the simpler effect each
    general one contains on the same joint (static friction -> dry friction: OCCAM judges the two
    against each other), and the parameters-only candidate."""
    effects = [sc for sc in screens if sc.candidate.effect != PARAMETERS_ONLY and math.isfinite(sc.predicted)]
    chosen = effects[: max(0, refit_top)]
    if chosen and chosen[0].gain > 0:
        close = [sc for sc in effects[len(chosen) : len(chosen) + EXTRA_REFITS] if sc.gain >= CLOSE_GAIN * chosen[0].gain]
        chosen += close
    for sc in list(chosen):
        simpler = (EFFECTS[sc.candidate.effect].generalizes, sc.candidate.joint)
        if simpler[0] and not any((c.candidate.effect, c.candidate.joint) == simpler for c in chosen):
            chosen += [c for c in effects if (c.candidate.effect, c.candidate.joint) == simpler]
    return chosen + [sc for sc in screens if sc.candidate.effect == PARAMETERS_ONLY]


def evaluate_candidates(
    spec: mujoco.MjSpec,
    experiments: Sequence[Experiment],
    *,
    candidates: Sequence[Candidate] | None = None,
    effects: Sequence[str] | None = None,
    refit_top: int = 3,
    max_nfev: int = 8,
    workers: int = 2,
    progress: Callable[[str], None] | bool | None = True,
    full: bool = True,
    start: mujoco.MjSpec | None = None,
    polish: int = 4,
    refit_at_floor: bool = False,
    widen: bool = True,
    staged_parameters_only: CandidateResult | None = None,
    current: HeldOutNRMSE | None = None,
) -> Ranking:
    """Screen every candidate (:func:`screen_candidates`), refit the ``refit_top`` best effects (and
    the simpler effect each general one contains, for :data:`OCCAM`) and the parameters-only
    candidate on the train runs, score them on the test runs; best first.

    A model under test whose test error is already at the noise floor (excess below
    :data:`MIN_EXCESS`) has that verdict whatever the refits find, so it is neither screened nor
    refitted unless ``refit_at_floor`` (the refits then only fill the ranking table; in the demo's
    third round they took 281 s of its 793 s, the screen alone 35 s).

    The screen is one linearized step and can rank the missing effect low: from a model that
    absorbed it in other parameters, a probe of the true size can fit worse than none (seen on the
    demo data, round 2: dry friction on theta2, 12th of 15, where its refit fitted train 13x better
    than the parameters alone). So with ``widen``, when no refitted candidate explains the error
    (:func:`_unexplained`), every other screened candidate is refitted before the verdict says the
    library has nothing; this costs time only then.

    ``staged_parameters_only``: the staged refit from the start values of the model under test's
    own structure, if one was made on these train runs from the same ``start`` (the previous
    round's :attr:`Ranking.staged` of the effect that made the model under test: the same stages
    on the same parameters, the effect's size starting elsewhere). The parameters-only candidate
    takes it as its staged refit instead of repeating it, and gets its polish from the model under
    test as always. Only with a ``start``: without one the staged refit starts from the model under
    test's own combinations, which are not the ones the round before started from.

    ``full`` refits are staged re-identifications from the combinations of ``start`` followed by
    ``polish`` iterations of the polish stage (see :func:`refit_candidate`): the missing effect's
    refitted model is the one to continue from. ``workers`` > 1 runs the
    refits in a process pool (each on one simulation thread); 1 runs them here on two threads.
    Progress lines go to stderr (or to a callable). ``current``: the model under test's test NRMSE
    (identification.compare.held_out_nrmse of ``spec`` on ``experiments``) if already made: its
    predictions are the model under test's test scores.
    """
    import time

    t0 = time.perf_counter()
    runs = _open_loop(experiments)
    train = [e for e in runs if e.split == "train"]
    test = [e for e in runs if e.split == "test"]
    if not train or not test:
        raise DatasetError("diagnose needs open-loop train and test runs (dataset split)")
    bars = progress is True  # a bar over the refits on a terminal (twin.progress); lines otherwise
    if progress is True:
        progress = say
    elif progress is False:
        progress = None
    cands = list(candidates) if candidates is not None else candidates_for(spec, effects=effects)
    floor = noise_floor(experiments)
    if current is None:
        current = held_out_nrmse(spec, experiments)
    if current.runs != tuple(e.name for e in test):
        raise ValueError(f"evaluate_candidates: current scores runs {current.runs}, the test runs are "
                         f"{tuple(e.name for e in test)}")  # fmt: skip
    current_test = score(test, list(current.predictions), floor)
    not_refitted = ""
    screens: list[Screen] = []
    if current_test.excess < MIN_EXCESS and not refit_at_floor:
        not_refitted = (f"the model under test is at the noise floor (test MSE {1 + current_test.excess:.2f}x the "
                        "sensor noise variance): no screen or refit can show a missing effect")  # fmt: skip
        if progress:
            progress(f"not screening or refitting: {not_refitted}")
    else:
        if progress:
            progress(f"screening {len(cands)} candidates (one Gauss-Newton step each) ...")
        # a full refit re-identifies every combination but the reference: so does each screen's step
        refitted = tuple(p for p in IDENTIFIABLE if p != REFERENCE) if full else None
        screens = screen_candidates(spec, cands, train, floor=floor, workers=workers, parameters=refitted)
        if progress:
            for sc in screens:
                progress(
                    f"  screen {sc.candidate.label:<28} predicted typical train MSE/noise {sc.predicted:10.2f}"
                )
    chosen = to_refit(screens, refit_top)
    xml = to_xml(spec)
    start_xml = to_xml(start) if start is not None and full else None

    def start_of(sc: Screen) -> float | None:
        """The screen's size if plausible, else its best probe; None (a grid start) if no probe
        beat the current model (the screen then keeps size and probe at 0)."""
        if sc.candidate.effect == PARAMETERS_ONLY:
            return None
        lo, hi = sc.candidate.size_range()
        inside = lo / 20.0 <= abs(sc.value) <= 10.0 * hi
        if inside and (sc.value > 0 or EFFECTS[sc.candidate.effect].signed):
            return sc.value
        return sc.probe if sc.probe > 0 else None

    staged: dict[str, CandidateResult] = {}  # each refitted candidate's staged refit from the start values

    def reused(sc: Screen) -> CandidateResult | None:
        """``staged_parameters_only`` as the parameters-only candidate's staged refit, if given."""
        if not (full and start is not None and staged_parameters_only is not None
                and sc.candidate.effect == PARAMETERS_ONLY):  # fmt: skip
            return None
        r = staged_parameters_only
        return replace(r, candidate=replace(r.candidate, effect=PARAMETERS_ONLY, joint=""), value=0.0,
                       stderr=math.nan, parameters=dict(r.parameters), seconds=0.0, start=STARTS[0],
                       message=REUSED)  # fmt: skip

    def refit_all(picked: list[Screen]) -> list[CandidateResult]:
        """Refit ``picked`` (in the pool if ``workers`` > 1), in completion order."""
        results: list[CandidateResult] = []
        if progress and picked:
            progress(f"refitting {len(picked)} candidates on {len(train)} train runs ...")
        # a task per (candidate, start), the longer staged refits first: three candidates make six
        # tasks that two workers share evenly, where three whole refits left one worker idle
        per_candidate = [(s,) for s in STARTS] if full else [STARTS]
        parts: dict[int, list[CandidateResult | str]] = {}
        tasks = []
        for starts in per_candidate:
            for k in range(len(picked)):
                given = reused(picked[k]) if starts == (STARTS[0],) else None
                if given is not None:
                    parts.setdefault(k, []).append(given)
                else:
                    tasks.append((k, starts))

        bar = Progress("diagnose refits", total=len(tasks), quiet=not bars, unit="refit")

        def done(k: int, part: CandidateResult | str) -> None:
            collect(k, part)
            if results:
                lead = min(results, key=lambda c: c.test.mean_nrmse)
                bar.update(status=f"best {lead.label.strip()} test NRMSE {lead.test.mean_nrmse:.4f}")
            else:
                bar.update()

        def collect(k: int, part: CandidateResult | str) -> None:
            parts.setdefault(k, []).append(part)
            if isinstance(part, CandidateResult) and part.start == STARTS[0]:
                staged[picked[k].candidate.label] = part
            if len(parts[k]) < len(per_candidate):
                return
            try:
                r = keep_better(parts[k]) if full else parts[k][0]
            except ParameterError as err:  # no start gave a physical model: not a candidate
                if progress:
                    progress(f"  {picked[k].candidate.label:<28} refit failed: {err}")
                return
            results.append(r)
            if progress:
                progress(
                    f"  [{len(results)}/{len(picked)}] {r.label:<28} test NRMSE {r.test.mean_nrmse:.4f}  ({r.seconds:.1f} s)"
                    + (f"  [{r.message}]" if r.message else "")
                )

        def args(k: int, starts: tuple[str, ...]) -> tuple:
            return (xml, picked[k].candidate, train, test, floor, max_nfev, start_of(picked[k]), full, start_xml,
                    polish, starts)  # fmt: skip

        with bar:
            if workers > 1 and len(tasks) > 1:
                with ProcessPoolExecutor(max_workers=workers) as pool:
                    futures = {pool.submit(_worker, args(k, starts)): k for k, starts in tasks}
                    for fut in as_completed(futures):
                        done(futures[fut], fut.result())
            else:  # here, on two simulation threads (the same results as on one)
                for k, starts in tasks:
                    done(k, _worker(args(k, starts), nthread=2))
        return results

    def with_runoff(results: list[CandidateResult]) -> list[CandidateResult]:
        """``results`` best first, a nested pair (:func:`_nested_pair`) polished further first
        (both, or the simpler alone when it leads on train and test: :func:`_runoff`)."""
        results = sorted(results, key=rank_key)
        pair = _nested_pair(results)
        if not (pair and full):
            return results
        polish = _runoff(pair)
        if progress and len(polish) == 1:
            progress(f"{polish[0].label} fits train and test at least as well as the effect containing it: "
                     f"{max_nfev} more polish iterations for it alone ...")  # fmt: skip
        elif progress:
            progress(f"runoff {pair[0].label} vs {pair[1].label} (one contains the other): "
                     f"{max_nfev} more polish iterations each ...")  # fmt: skip
        args = [(r, train, test, floor, max_nfev) for r in polish]
        if workers > 1 and len(polish) > 1:
            with ProcessPoolExecutor(max_workers=2) as pool:
                longer = list(pool.map(_continue_polish, args))
        else:  # one refit on both threads (the same result as on one)
            longer = [_continue_polish(a, nthread=2) for a in args]
        for old, new in zip(polish, longer, strict=True):
            if progress:
                progress(f"  {new.label:<28} test NRMSE {old.test.mean_nrmse:.4f} -> {new.test.mean_nrmse:.4f}")
        return sorted([r for r in results if r not in polish] + longer, key=rank_key)

    results = with_runoff(refit_all(chosen))
    widened = 0
    if widen and chosen and _unexplained(results, current_test):
        done = {sc.candidate.label for sc in chosen}
        rest = [sc for sc in screens if sc.candidate.label not in done and math.isfinite(sc.predicted)]
        if rest:
            if progress:
                progress(f"no refitted candidate explains the error: refitting the {len(rest)} the screen ranked lower ...")
            before = [r.label for r in _nested_pair(results) or ()]
            more = refit_all(rest)
            widened = len(rest)
            merged = sorted(results + more, key=rank_key)
            after = [r.label for r in _nested_pair(merged) or ()]
            results = merged if after == before else with_runoff(merged)
    text, missing = verdict(results, current_test, negligible_as_parameters=widened > 0)
    return Ranking(
        results=tuple(results),
        screens=tuple(screens),
        current_test=current_test,
        floor=floor,
        verdict=text,
        missing=missing,
        staged=staged,
        seconds=time.perf_counter() - t0,
        not_refitted=not_refitted,
        widened=widened,
    )
