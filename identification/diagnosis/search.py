"""One diagnosis round: which physical effect is missing from a model, by one algorithm.

1. Cut the open-loop runs into multiple-shooting windows (identification.diagnosis.windows) and
   estimate the sensor noise (identification.diagnosis.noise).
2. Refit the model's own structure: every parameter and every effect's size on the train runs
   (the null; identification.diagnosis.refit: the staged identification for a model in the
   rotpend form, a MAP fit under priors for any other rig, both for the rotpend form when the
   priors are stated, the lower MAP cost kept).
3. Score-test every candidate effect of the library at the null fit (identification.diagnosis.screen).
4. Refit the :data:`REFIT_TOP` best-scoring candidates, each with every parameter, and the null's
   own structure by the same refit ("parameters only"). A staged refit's stages start from the
   reference's combinations with the null's effect sizes, its polish from the better of their end
   and the null itself; a candidate's windows start from the better of the null's states and their
   readings, fitted on the model with the effect (the null took up part of the missing effect in
   its combinations and its states; identification.diagnosis.refit.started_states). A refit stops
   after a budget of iterations, short of its optimum: the gain of a candidate's refit over the
   null it started from holds what those iterations gain without any effect too (on the demo's
   first round the null's structure refitted so gains LR 416 over the null, against a level of
   9). Each candidate's refit with its effect removed, its windows' states re-fitted, is a fit of
   the null's structure by the same budget as well (identification.diagnosis.refit.without_added).
   The test's null is the best of these fits of the null's structure, so an effect is credited
   only with what it adds to a refit of the same budget. The score test is the Lagrange-multiplier
   test at the null's optimum: when that best fit beats the screened null by the test's level, the
   screen was made off it. That fit may be a candidate's refit with its effect removed, whose other
   values the effect shaped, so it is polished first: least squares from it with the null's
   structure held (identification.diagnosis.refit.polished, the search's budget of iterations),
   toward the optimum of that structure nearest it. Every candidate is screened again there, and the ones its screen picks
   that were not refitted yet are refitted with it as their start (the windows' states and the
   polish's second start; the stages start from the reference's combinations, as in every
   refit), until a screen picks none new. On a backlash of 0.03 rad (seed 11 of the slow matrix) the null takes it
   up (P1 2.4x, train MSE over 1600 noise variances) and the backlash scores 0 there, the best of
   the first refits a static friction's (LR 30); screened again at the best fit of the null's
   structure (a candidate's refit without its effect, 524) polished (514), the backlash scores
   first (322) and is named at 0.0297 rad.
5. Decide by one likelihood-ratio test (identification.diagnosis.select). It reads the train
   windows; the test windows' scores (an x0 fit per window, a fifth of a refit's time) are made
   for the two refits it reports on them, the test's null and the accepted refit. The accepted
   refit is first refitted once more from its own end (its parameters, effect sizes and windows'
   states), the lower MAP cost kept: a refit ends on its iteration budget, and the size the
   decision reports is the fitted one, not where a budget left it (a quadratic drag hidden at
   6.7e-6 N m s^2/rad^2 was accepted at 7.8e-6, train MSE 1.9 noise variances; refitted from there,
   6.6e-6 and 0.82, the true plant's 0.79). The refit only lowers the winner's cost, so it raises
   its statistic and changes no choice among the candidates.

The refits and the screen's probe simulations are independent tasks run by an executor
(identification.diagnosis.executor): local processes, or a Dask cluster. A task's result does
not depend on where it runs or on how many threads it simulates on, so neither does the decision.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import mujoco

from identification.compare import estimated_predictions, open_loop
from identification.diagnosis.candidate import Candidate, candidates_for
from identification.diagnosis.executor import Executor, LocalExecutor
from identification.diagnosis.noise import Scores, noise_floor, score
from identification.diagnosis.refit import (
    Data,
    Refit,
    RefitTask,
    best_of,
    best_per,
    estimators,
    fit_parameters,
    polished,
    run_refits,
    tested,
)
from identification.diagnosis.screen import Screen, screen
from identification.diagnosis.select import Decision, accepted_of, critical, decide, statistic_of
from identification.diagnosis.windows import diagnosis_windows
from identification.experiments import Experiment
from identification.rig_parameters import DEFAULT_PRIORS, PriorWidths
from twin.effects import EFFECTS
from twin.errors import DatasetError
from twin.mjwarnings import collected_warnings
from twin.parameters import to_xml
from twin.progress import Progress, Stopwatch, say
from twin.reproducible import on_one_blas_thread

REFIT_TOP = 3
"""Candidates refitted to convergence, best score first. The score test is one linearized step
from a fit that the missing effect biased: it puts the missing effect among the first few, not
always first, and the refits cost one fit each."""


@dataclass(frozen=True)
class Search:
    """A diagnosis round: the ``decision``, the test's ``null`` (the best fit of the null's
    structure, module doc step 4), every candidate's screen (best first), the
    refits (best statistic first; only the accepted one scored on the test windows, module doc
    step 5), the model under test's test-window scores
    (``current``), the noise floor (rad per joint), the wall time and its split by phase
    (``phases``: name -> seconds, twin.progress.Stopwatch)."""

    decision: Decision
    null: Refit = field(repr=False)
    screens: tuple[Screen, ...]
    refits: tuple[Refit, ...] = field(repr=False)
    current: Scores = field(repr=False)
    floor: dict[str, float]
    seconds: float = 0.0
    phases: dict[str, float] = field(default_factory=dict)

    @property
    def accepted(self) -> Refit | None:
        """The refit of the missing effect (None unless the decision names one)."""
        d = self.decision
        for r in self.refits:
            if d.missing and r.added is not None and (r.added.effect, r.added.joint) == (d.effect, d.joint):
                return r
        return None


def diagnosis_data(spec: mujoco.MjSpec, experiments: Sequence[Experiment]) -> Data:
    """The open-loop train and test runs, those chaotic on ``spec`` and the undriven ones cut into
    multiple-shooting windows (identification.diagnosis.windows.diagnosis_windows), and the noise
    floor of every run."""
    runs = open_loop(experiments)
    train = [e for e in runs if e.split == "train"]
    test = [e for e in runs if e.split == "test"]
    if not train or not test:
        raise DatasetError("diagnose needs open-loop train and test runs (dataset split)")
    return Data(tuple(diagnosis_windows(spec, train)), tuple(diagnosis_windows(spec, test)), noise_floor(experiments))


def to_refit(screens: Sequence[Screen]) -> list[Screen]:
    """The screens to refit, best first: the best one, and the next of the :data:`REFIT_TOP` best
    whose score statistic passes the level the refit's likelihood ratio must pass (at the null the
    two statistics agree to first order, so a score below the level predicts a refit that the test
    rejects); and for each effect among them that contains a simpler one on the same place (static
    friction contains dry friction) the simpler one's screen, because the decision compares the
    two by the same test."""
    level = critical(1)
    picked = [sc for k, sc in enumerate(screens[:REFIT_TOP]) if k == 0 or sc.statistic > level]
    for sc in list(picked):
        simpler = EFFECTS[sc.candidate.effect].generalizes
        picked += [o for o in screens if (o.candidate.effect, o.candidate.joint) == (simpler, sc.candidate.joint)
                   and o not in picked]  # fmt: skip
    return picked


def start_size(sc: Screen) -> float:
    """A refit's start size: the screen's step, or (when the screen found no step that lowers the
    cost) the effect's smallest size, where the refit starts at the null's cost. The refit's
    bounds clip it (identification.diagnosis.candidate.effect_parameter)."""
    found = sc.size != 0 if sc.candidate.signed else sc.size > 0
    return sc.size if found else sc.candidate.typical[0] / 20.0


def current_scores(spec: mujoco.MjSpec, data: Data, *, null: Refit | None = None, nthread: int = 2) -> Scores:
    """The model under test on the test windows, each from its fitted initial state (the thread
    count changes no bit of a simulation, identification.compare.simulate_experiments): the scores
    of ``null`` when it is the model under test already scored on them (the previous round's
    joint refit is the next round's model and null), the same x0 fits."""
    if null is not None and null.test is not None and to_xml(null.spec) == to_xml(spec):
        return null.test
    with collected_warnings():
        return score(data.test, estimated_predictions(spec, data.test, nthread=nthread), data.floor)


def prior_cost(spec: mujoco.MjSpec, reference: mujoco.MjSpec, priors: PriorWidths | None) -> float:
    """The sum of squared prior z-scores of ``spec``'s own parameter values."""
    return float(sum(p.prior.z(p.value) ** 2 for p in fit_parameters(spec, reference=reference, priors=priors)
                     if p.prior is not None))  # fmt: skip


@on_one_blas_thread
def search(
    spec: mujoco.MjSpec,
    experiments: Sequence[Experiment],
    *,
    reference: mujoco.MjSpec | None = None,
    priors: PriorWidths | None = DEFAULT_PRIORS,
    effects: Sequence[str] | None = None,
    candidates: Sequence[Candidate] | None = None,
    executor: Executor | None = None,
    null: Refit | None = None,
    data: Data | None = None,
    max_nfev: int = 8,
    start_sizes: Mapping[str, float] | None = None,
    stated_priors: bool | None = None,
    polish: bool = True,
    quiet: bool = False,
) -> Search:
    """One diagnosis round on ``spec`` (module doc). ``reference``: the model whose values the
    priors are centred on (default ``spec``); ``null``: the null refit if already made on these
    data (the previous round's joint refit); ``candidates`` or ``effects`` restrict the search;
    ``start_sizes`` gives a refit's start size by candidate label instead of the screen's;
    ``stated_priors`` (default: whether ``reference`` is given) selects the estimators
    (identification.diagnosis.refit.estimators); ``polish=False`` leaves out the accepted refit's
    refit from its own end (module doc, step 5) for a caller that refits it from there anyway
    (identification.diagnosis.improve's joint refit)."""
    t0 = time.perf_counter()
    stated = reference is not None if stated_priors is None else stated_priors
    reference = reference if reference is not None else spec
    data = data if data is not None else diagnosis_data(spec, experiments)
    executor = executor if executor is not None else LocalExecutor(1)
    cands = list(candidates) if candidates is not None else candidates_for(spec, effects=effects)
    cut = sum(1 for e in data.train + data.test if "@" in e.name)
    say(f"diagnose: {len(data.train)} train and {len(data.test)} test runs ({cut} multiple-shooting windows), "
        f"{len(cands)} candidates", quiet=quiet)  # fmt: skip
    clock = Stopwatch()
    with clock.phase("model under test"):
        current = current_scores(spec, data, null=null)
    ests = estimators(spec, stated_priors=stated)
    ref_xml = to_xml(reference)
    if null is None:
        say("refitting the model's own structure (the null) ...", quiet=quiet)
        tasks = [RefitTask(to_xml(spec), data, ref_xml, priors, max_nfev, e, stated, keep_jacobian=True,
                           from_model=False, start=f"model under test, {e.value}") for e in ests]  # fmt: skip
        with clock.phase("null refit"):
            null = best_of(run_refits(executor, tasks))
    again = [RefitTask(null.xml, data, ref_xml, priors, max_nfev, e, stated, initial=null.initial, from_model=False,
                       start=f"the null, refitted as the candidates, {e.value}") for e in ests]  # fmt: skip
    screens, fits, refits, again = _screened_refits(null, cands, data, executor, clock, again, reference=reference,
                                                    priors=priors, max_nfev=max_nfev, start_sizes=start_sizes or {},
                                                    quiet=quiet)  # fmt: skip
    null = best_of(fits)
    refits = sorted(refits, key=lambda r: (-statistic_of(r, null), r.label))
    if polish:
        with clock.phase("polish"):
            refits = _polished(null, refits, again, executor, quiet)
    with clock.phase("test windows"):
        null, refits = _tested(null, refits, data, quiet)
    # the same prior terms on both sides: a staged refit (rotpend form) has none
    decision = decide(null, refits, current, current_prior=prior_cost(spec, reference, priors) if null.prior_z else 0.0)
    return Search(decision=decision, null=null, screens=tuple(screens), refits=tuple(refits), current=current,
                  floor=dict(data.floor), seconds=time.perf_counter() - t0, phases=clock.phases)  # fmt: skip


def _screened_refits(null: Refit, cands: Sequence[Candidate], data: Data, executor: Executor, clock: Stopwatch,
                     again: Sequence[RefitTask], *, reference: mujoco.MjSpec, priors: PriorWidths | None,
                     max_nfev: int, start_sizes: Mapping[str, float], quiet: bool,
                     ) -> tuple[list[Screen], list[Refit], list[Refit], list[RefitTask]]:  # fmt: skip
    """Module doc, steps 3 and 4: the last screen, every fit of the null's structure, the
    candidates' refits and the last tasks that refitted the null's structure. ``again``: those
    tasks from ``null`` (one per estimator); a candidate's task is one of them with the candidate
    added. Screened again at the best fit of the null's structure while it beats the screened
    null by the test's level and the screen there picks a candidate not refitted yet."""
    screened, fits, refits, again = null, [null], [], list(again)
    nulls = again  # the null's structure refitted beside the first screen's candidates
    while True:
        with clock.phase("score test"):
            screens = _screens(screened, cands, data, executor, quiet)
        done = {r.label for r in refits}
        new = [sc for sc in to_refit(screens) if sc.candidate.label not in done]
        if not new:
            return screens, fits, refits, again
        again = [replace(t, xml=screened.xml, initial=screened.initial) for t in again]
        tasks = [replace(t, added=sc.candidate, size=start_sizes.get(sc.candidate.label, start_size(sc)),
                         also_without=True, start="") for sc in new for t in again]  # fmt: skip
        with clock.phase("candidate refits"):
            fits, refits = _refits(screened, fits, refits, nulls, tasks, len(again), executor, quiet)
        if statistic_of(best_of(fits), screened) <= critical(1):
            return screens, fits, refits, again
        say("  the screen was not at the null's optimum: screening again at the best fit of its structure, "
            "polished", quiet=quiet)  # fmt: skip
        with clock.phase("null polish"):
            screened = _polished_null(best_of(fits), data, reference=reference, priors=priors, max_nfev=max_nfev,
                                      quiet=quiet)  # fmt: skip
        fits, nulls = [*fits, screened], []


def _polished_null(best: Refit, data: Data, *, reference: mujoco.MjSpec, priors: PriorWidths | None, max_nfev: int,
                   quiet: bool) -> Refit:  # fmt: skip
    """``best`` (the best fit of the null's structure) polished toward the nearest stationary point
    of that structure (identification.diagnosis.refit.polished), where the score test is made:
    ``best`` may be a candidate's refit with its effect removed, whose other values the effect shaped."""
    out = polished(best, data, reference=reference, priors=priors, max_nfev=max_nfev)
    say(f"  polish of the null's structure: train MSE/noise {best.train.mse:.2f} -> {out.train.mse:.2f} "
        f"({out.seconds:.0f} s)", quiet=quiet)  # fmt: skip
    return out


def _screens(null: Refit, cands: Sequence[Candidate], data: Data, executor: Executor, quiet: bool) -> list[Screen]:
    if not cands:
        return []
    with Progress("score test", total=3 * len(cands), quiet=quiet, unit="probe") as bar:
        out = screen(null, cands, data, executor=_Counting(executor, bar))
    for sc in out:
        say(f"  score {sc.candidate.label:<28} {sc.statistic:12.1f}", quiet=quiet)
    return out


def _refits(screened: Refit, fits: Sequence[Refit], refits: Sequence[Refit], nulls: Sequence[RefitTask],
            tasks: Sequence[RefitTask], per: int, executor: Executor, quiet: bool) -> tuple[list[Refit], list[Refit]]:  # fmt: skip
    """``fits`` of the null's structure and the candidates' ``refits`` with ``tasks``' added:
    ``per`` consecutive tasks per refit (one per estimator, the lower MAP cost kept), ``nulls``
    (none, or ``per`` of them) the null's structure refitted from ``screened``; each candidate's
    refit without its effect is a fit of the null's structure too (module doc, step 4)."""
    with Progress("refits", total=len(nulls) + len(tasks), quiet=quiet, unit="refit") as bar:
        done = run_refits(executor, [*nulls, *tasks], on_done=lambda _i, _r: bar.update())
    again, out = (best_per(done[:per], per) if nulls else []), best_per(done[len(nulls):], per)
    for r in again:
        say(f"  refit {r.label:<28} {'':>18} LR {statistic_of(r, screened):10.1f}  train MSE/noise "
            f"{r.train.mse:.2f}  ({r.seconds:.0f} s, {r.start})", quiet=quiet)  # fmt: skip
    fits = [*fits, *again, *(r.without for r in out if r.without is not None)]
    null = best_of(fits)
    if null is not screened:
        say(f"  the best fit of the null's structure: {null.start} (train MSE/noise {null.train.mse:.2f})", quiet=quiet)
    for r in out:
        say(f"  refit {r.label:<28} size {r.value:.4g} {r.added.unit}  LR {statistic_of(r, null):10.1f}  "  # type: ignore[union-attr]
            f"train MSE/noise {r.train.mse:.2f}  ({r.seconds:.0f} s, {r.start})", quiet=quiet)
    return fits, [*refits, *out]


def _polished(null: Refit, refits: Sequence[Refit], like: Sequence[RefitTask], executor: Executor,
              quiet: bool) -> list[Refit]:  # fmt: skip
    """``refits`` with the one the test accepts (if any) refitted from its own end (module doc, step
    5) by the tasks ``like`` (one per estimator) started there, the lower MAP cost kept."""
    winner = accepted_of(null, refits)
    if winner is None:
        return list(refits)
    tasks = [replace(t, xml=winner.xml, added=winner.added, size=winner.value, initial=winner.initial,
                     from_model=True, start=f"{winner.label} from its refit, {t.estimator.value}") for t in like]  # fmt: skip
    with Progress("polish", total=len(tasks), quiet=quiet, unit="refit") as bar:
        again = best_of(run_refits(executor, tasks, on_done=lambda _i, _r: bar.update()))
    if again.cost >= winner.cost:
        return list(refits)
    # the ratios from the model the winner started from, as the other refits' are
    polished = replace(again, ratio={n: q * winner.ratio.get(n, 1.0) for n, q in again.ratio.items()},
                       start=f"{winner.start}, then {again.start}", seconds=winner.seconds + again.seconds)  # fmt: skip
    say(f"  polish {polished.label:<27} size {polished.value:.4g} {polished.added.unit}  LR "  # type: ignore[union-attr]
        f"{statistic_of(polished, null):10.1f}  train MSE/noise {polished.train.mse:.2f}  ({again.seconds:.0f} s)",
        quiet=quiet)  # fmt: skip
    return [polished if r is winner else r for r in refits]


def _tested(null: Refit, refits: Sequence[Refit], data: Data, quiet: bool) -> tuple[Refit, list[Refit]]:
    """``null`` and the refit the decision accepts (if any) scored on the test windows: the
    decision reads only those two there (identification.diagnosis.select.decide)."""
    winner = accepted_of(null, refits)
    null = tested(null, data)
    scored = tested(winner, data) if winner is not None else None
    say(f"  test MSE/noise: null {null.test.mse:.2f}" + (f", {scored.label} {scored.test.mse:.2f}" if scored else ""),  # type: ignore[union-attr]
        quiet=quiet)  # fmt: skip
    out = [scored if r is winner else r for r in refits]
    return null, out


class _Counting:
    """An executor whose map advances a progress bar as tasks finish."""

    def __init__(self, inner: Executor, bar: Progress) -> None:
        self.inner, self.bar = inner, bar

    def map(self, fn, tasks):
        return self.inner.map(fn, tasks, on_done=lambda _i, _r: self.bar.update())
