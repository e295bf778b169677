"""MAP refits of a model structure on the diagnosis runs: every physical parameter of the rig, the
size of every effect in the model, and optionally one added candidate effect.

The parameters are the rig's physical ones (identification.rig_parameters: masses, centre-of-mass
offsets, axis inertias, hinge damping, a filtered motor's gain and lag) under Gaussian priors
centred on a reference model (the published or measured values), so every fit is the MAP point of
the same posterior and "parameters only" is the same fit with no effect added. The data are the
multiple-shooting windows of the open-loop runs (identification.diagnosis.windows), each from
initial angles and velocities fitted with the parameters, weighted by the noise floor.

Two estimators find the point (:class:`Estimator`, :func:`estimators`): the MAP fit itself, and for
a model in the rotpend form the staged identification, whose stages decouple combinations that a
missing effect biased. Under priors the user stated (``--priors``) a rotpend-form refit runs both
and keeps the lower MAP cost; the staged fit's cost then carries the priors' terms too
(:func:`with_prior_terms`). Without stated priors its refits are staged only, and a combination
that moved far from its start is flagged instead (identification.diagnosis.select).
"""

from __future__ import annotations

import enum
import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from identification.compare import estimated_predictions
from identification.diagnosis.candidate import Candidate, effect_parameter, shape_parameter
from identification.diagnosis.noise import Scores, relative_weights, score
from identification.experiments import Experiment
from identification.fitting import FitParameter, FitResult, fit
from identification.rig_parameters import DEFAULT_PRIORS, PriorWidths, rig_fit_parameters
from twin.effects import EFFECTS, add_effect, effect_value, effects_present
from twin.errors import ModelError, ParameterError
from twin.mjwarnings import collected_warnings
from twin.parameters import to_xml
from twin.shapes import copy_shapes, shapes_present


@dataclass(frozen=True)
class Refit:
    """One MAP refit: the fitted model and its scores on the train and test windows.

    ``added``: the candidate this refit adds (None: the model's own structure, "parameters only");
    ``value`` and ``stderr`` its fitted size and standard error (NaN without one). ``effects``:
    every effect in the fitted model (effect, place, size). ``parameters``: the fitted physical
    parameters by name; ``prior_z`` their z-scores against the priors; ``ratio`` each positive
    one's value over its start. ``cost``: the MAP objective in noise units, the data's chi2
    (``train.chi2``) plus the priors' sum of squared z-scores. ``test``: the scores on the test
    windows, each from its fitted state (None until :func:`tested` scores it: a refit run as an
    executor task is not, since only the refits a decision keeps are looked at on the held-out
    runs, and that x0 fit is a fifth of a refit's time). ``initial``: the fitted initial
    state per train window. ``jacobian``/``residual``: the fit's at its end point, kept for a score
    test (None unless asked for). ``shapes``: every effect shape in the fitted model (label
    "effect.name@joint", value; twin.shapes) and ``timestep`` its integrator's step (s).
    ``without``: this refit's model with its added effect removed, a fit of the model's own
    structure (:func:`without_added`; None unless the task asked for it). ``effect_stderr``: the
    standard error of every effect's size by label "effect@place" (only of those the fit's last
    Jacobian covered: every effect of a refit with ``keep_jacobian``).
    """

    added: Candidate | None
    value: float
    stderr: float
    effects: tuple[tuple[str, str, float], ...]
    parameters: Mapping[str, float]
    prior_z: Mapping[str, float]
    ratio: Mapping[str, float]
    train: Scores
    cost: float
    xml: str = field(repr=False)
    test: Scores | None = None
    initial: tuple[Mapping[str, tuple[float, float]], ...] = field(repr=False, default=())
    seconds: float = 0.0
    start: str = ""
    jacobian: np.ndarray | None = field(default=None, repr=False)
    residual: np.ndarray | None = field(default=None, repr=False)
    shapes: tuple[tuple[str, float], ...] = ()
    timestep: float = math.nan
    without: Refit | None = field(default=None, repr=False)
    effect_stderr: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not math.isfinite(self.cost) or self.cost < 0:
            raise ValueError(f"Refit: cost {self.cost!r} must be finite and >= 0")

    @property
    def label(self) -> str:
        return self.added.label if self.added is not None else "parameters only"

    @property
    def spec(self) -> mujoco.MjSpec:
        return mujoco.MjSpec.from_string(self.xml)

    @property
    def test_mse(self) -> float:
        """The test windows' mean squared residual in noise variances (NaN until :func:`tested`)."""
        return self.test.mse if self.test is not None else math.nan

    @property
    def prior_cost(self) -> float:
        return float(sum(z * z for z in self.prior_z.values()))

    def interval(self, z: float = 1.959963984540054) -> tuple[float, float]:
        """The added effect's (low, high) interval at ``z`` standard errors (NaN without one)."""
        return (self.value - z * self.stderr, self.value + z * self.stderr)

    def effect_interval(self, effect: str, place: str, z: float = 1.959963984540054) -> tuple[float, float]:
        """The (low, high) interval at ``z`` standard errors of the size of ``effect`` on ``place``
        in this refit's model (NaN when the fit gave it no standard error)."""
        value = dict(((n, j), v) for n, j, v in self.effects).get((effect, place), math.nan)
        se = self.effect_stderr.get(f"{effect}@{place}", math.nan)
        return (value - z * se, value + z * se)


def tested(refit: Refit, data: Data, *, nthread: int = 2) -> Refit:
    """``refit`` with its scores on ``data``'s test windows (each from its fitted initial state,
    the model held; identification.compare.estimated_predictions), or as it is if it has them."""
    if refit.test is not None:
        return refit
    with collected_warnings():
        predictions = estimated_predictions(refit.spec, data.test, nthread=nthread)
    return replace(refit, test=score(data.test, predictions, data.floor))


def prior_reference(reference: mujoco.MjSpec, spec: mujoco.MjSpec) -> mujoco.MjSpec:
    """``reference`` with the structure-changing effects of ``spec`` (a backlash moves a share of
    its body's inertia into the rotor), so that its bodies compare with ``spec``'s."""
    out = reference.copy()
    for name, joint, value in effects_present(spec):
        if name == "backlash" and effect_value(out, name, joint=joint) == 0:
            add_effect(out, name, value, joint=joint)
    return out


def fit_parameters(
    spec: mujoco.MjSpec, *, reference: mujoco.MjSpec, priors: PriorWidths | None = DEFAULT_PRIORS,
    added: Candidate | None = None, size: float | None = None, shapes: Sequence[str] = (),
) -> list[FitParameter]:
    """The rig's physical parameters (priors centred on ``reference``), every effect in ``spec``
    at its size, ``added`` starting at ``size`` (``spec`` must have it at that size already), and
    the effect shapes ``shapes`` (labels, twin.shapes) at their values."""
    params = rig_fit_parameters(spec, priors=priors, reference=prior_reference(reference, spec))
    for name, joint, value in effects_present(spec):
        if added is not None and (name, joint) == (added.effect, added.joint):
            continue
        params.append(effect_parameter(name, joint, value, typical=EFFECTS[name].typical_range(joint, spec)))
    if added is not None:
        params.append(effect_parameter(added.effect, added.joint, float(size), typical=added.typical))
    return params + [shape_parameter(spec, label) for label in shapes]


@dataclass(frozen=True)
class Data:
    """The runs a refit fits and scores: train and test windows, the noise floor per joint (rad)."""

    train: tuple[Experiment, ...]
    test: tuple[Experiment, ...]
    floor: Mapping[str, float]

    def __post_init__(self) -> None:
        if not self.train or not self.test:
            raise ValueError("refit data: needs train and test windows")

    @property
    def weights(self) -> dict[str, float]:
        return {j: 1.0 / s for j, s in self.floor.items()}


class Estimator(enum.Enum):
    """How a refit finds its point of the posterior."""

    STAGED = "staged"  # the staged identification from the start model's combinations (rotpend form)
    MAP = "map"  # one MAP fit of the rig's physical parameters under the priors (any rig)


def estimators(spec: mujoco.MjSpec, *, stated_priors: bool) -> tuple[Estimator, ...]:
    """The estimators a refit of ``spec`` runs, the lower MAP cost kept: the staged identification
    for a model in the rotpend form, the MAP fit for any other; both for the rotpend form under
    stated priors. The staged stages decouple the combinations that a missing effect biased
    (with backlash hidden P1 went to 2x, and a MAP fit from there stayed in that basin); under
    priors stated by the user (published masses, a datasheet) the MAP fit is what pulls a
    combination that absorbed a missing effect (P1 taking up a transport delay) back to where the
    priors allow, and so lets the effect explain the data."""
    from identification.rig_parameters import in_rotpend_form

    if not in_rotpend_form(spec):
        return (Estimator.MAP,)
    return (Estimator.STAGED, Estimator.MAP) if stated_priors else (Estimator.STAGED,)


@dataclass(frozen=True)
class RefitTask:
    """One refit as plain data for an executor (:func:`run_refit`): the start model's MJCF, the
    runs, the priors' centre (MJCF) and widths, the estimator, the candidate added at start size
    ``size`` (None: the model's own structure), the windows' initial states, the line searches
    (see :func:`refit`), whether to keep the Jacobian, and a label for the start. ``from_model``:
    a staged refit starts from the combinations of the start model (else of the priors' centre);
    ``shapes``: effect shapes fitted too (labels, twin.shapes); ``also_without``: the refit carries
    its model without the added effect too (:attr:`Refit.without`)."""

    xml: str
    data: Data
    reference_xml: str
    priors: PriorWidths | None
    max_nfev: int
    estimator: Estimator
    stated_priors: bool = False
    added: Candidate | None = None
    size: float | None = None
    initial: tuple[Mapping[str, tuple[float, float]], ...] | None = None
    search: tuple[tuple[str, str, float, float], ...] = ()
    keep_jacobian: bool = False
    start: str = ""
    from_model: bool = True
    shapes: tuple[str, ...] = ()
    also_without: bool = False


def run_refit(task: RefitTask, *, nthread: int = 1) -> Refit | None:
    """:func:`refit` of a :class:`RefitTask` (any executor; its simulations on ``nthread``
    threads, which does not change a bit of the result), not scored on the test windows (the
    caller scores the refits it keeps, :func:`tested`), with :attr:`Refit.without` when the task
    says ``also_without``; None as :func:`refit` says."""
    spec = mujoco.MjSpec.from_string(task.xml)
    reference = mujoco.MjSpec.from_string(task.reference_xml)
    out = _run(task, spec, reference, nthread)
    if out is None or not task.also_without or out.added is None:
        return out
    return replace(out, without=without_added(out, task.data, reference=reference, priors=task.priors, nthread=nthread))


def _run(task: RefitTask, spec: mujoco.MjSpec, reference: mujoco.MjSpec, nthread: int) -> Refit | None:
    return refit(spec, task.data, reference=reference, added=task.added, size=task.size, priors=task.priors,
                 max_nfev=task.max_nfev, nthread=nthread, keep_jacobian=task.keep_jacobian, initial=task.initial,
                 search=task.search, start_from=spec if task.from_model else None, start=task.start,
                 estimator=task.estimator, stated_priors=task.stated_priors, shapes=task.shapes,
                 held_out=False)  # fmt: skip


def run_refits(executor, tasks: Sequence[RefitTask], *, on_done=None) -> list[Refit | None]:
    """Every task's refit (:func:`run_refit`) in task order: through ``executor``, each on its
    ``task_threads`` simulation threads, or a lone task here on two, where it would leave a worker
    idle (the thread count changes no bit of a refit)."""
    if len(tasks) == 1:
        out = [run_refit(tasks[0], nthread=2)]
        if on_done is not None:
            on_done(0, out[0])
        return out
    return list(executor.map(functools.partial(run_refit, nthread=executor.task_threads), tasks, on_done=on_done))


def best_of(refits: Sequence[Refit | None]) -> Refit:
    """The refit of lowest MAP cost (ties: by start label, so the choice is the same everywhere);
    None entries (a staged refit that gave way to its MAP twin, :func:`refit`) are skipped."""
    return min((r for r in refits if r is not None), key=lambda r: (r.cost, r.start))


def best_per(refits: Sequence[Refit | None], per: int) -> list[Refit]:
    """:func:`best_of` each run of ``per`` consecutive refits (one per estimator of one start)."""
    return [best_of(refits[k:k + per]) for k in range(0, len(refits), per)]


def refit(
    spec: mujoco.MjSpec,
    data: Data,
    *,
    reference: mujoco.MjSpec,
    added: Candidate | None = None,
    size: float | None = None,
    priors: PriorWidths | None = DEFAULT_PRIORS,
    max_nfev: int = 8,
    nthread: int = 1,
    keep_jacobian: bool = False,
    initial: Sequence[Mapping[str, tuple[float, float]]] | None = None,
    search: Sequence[tuple[str, str, float, float]] = (),
    start_from: mujoco.MjSpec | None = None,
    start: str = "",
    estimator: Estimator | None = None,
    stated_priors: bool = False,
    shapes: Sequence[str] = (),
    held_out: bool = True,
) -> Refit | None:
    """MAP refit of ``spec`` (plus ``added`` at start size ``size``, and with the effect shapes
    ``shapes`` free: labels, twin.shapes) on ``data`` (module doc).

    Every window starts from ``initial`` (per train window {joint: (angle rad, velocity rad/s)}),
    or from the states fitted to it on ``spec`` with the parameters held: started from its first
    reading at rest instead, a swing's phase error would drive the parameters' first steps. With
    ``added``, each window starts from the better of ``initial`` and its readings, fitted on the
    model with the effect (:func:`started_states`).

    Effects switch (a backlash's contacts, dry friction's sticking), so the cost is rough in their
    sizes at the scale of a finite-difference step, and least squares needs a start near the
    minimum: before it, the size of ``added`` is searched within a factor 2 of ``size`` (over
    [low / 2, 2 high] of its typical range if ``size`` lies outside it), and each (effect, place, low, high) of ``search`` over its bracket, by golden section
    (:func:`line_search`), the other parameters held; a search that does not beat its start keeps it.

    ``estimator`` (default: the first of :func:`estimators`): :attr:`Estimator.STAGED` is
    :func:`staged_refit` from the combinations of ``start_from`` (default ``reference``), its cost
    with the priors' terms when ``stated_priors``; if a stage leaves the physical region (or its
    start cannot be simulated with the model's effects), the MAP fit instead, or None when
    :func:`estimators` runs the MAP fit of this refit alongside (under stated priors): that fit
    would be this one's, bit for bit. :attr:`Estimator.MAP` is the MAP fit from ``spec``'s values.
    ``held_out``: score the result on the test windows too (:func:`tested`).
    """
    estimator = estimator if estimator is not None else estimators(spec, stated_priors=False)[0]
    start = start or estimator.value
    if added is not None and initial is not None:
        with collected_warnings():
            initial = started_states(spec, data, added=added, size=float(size), initial=initial, nthread=nthread)
    if estimator is Estimator.STAGED:
        try:
            out = staged_refit(spec, data, reference=start_from if start_from is not None else reference,
                               added=added, size=size, max_nfev=max_nfev, nthread=nthread,
                               keep_jacobian=keep_jacobian, search=search, start=start, initial=initial,
                               shapes=shapes)  # fmt: skip
            out = with_prior_terms(out, reference=reference, priors=priors) if stated_priors else out
        # a stage's coordinates left the physical region (g1 = G - g2 < 0), or the start's combinations
        # cannot hold a backlash's rotor at the model's timestep (twin.effects)
        except (ParameterError, ModelError) as err:
            if Estimator.MAP in estimators(spec, stated_priors=stated_priors):
                return None
            start = f"{start}: MAP from the model (the staged refit failed: {err})"
        else:
            return tested(out, data, nthread=nthread) if held_out else out
    t0 = time.perf_counter()
    with collected_warnings():
        if initial is None:
            initial = estimated_initial(spec, data, nthread=nthread)
        base = searched(spec, data, added=added, size=size, search=search, initial=initial, nthread=nthread)
        if added is not None:
            size = effect_value(base, added.effect, joint=added.joint)
        params = fit_parameters(base, reference=reference, priors=priors, added=added, size=size, shapes=shapes)
        result = fit(base, data.train, params, estimate_initial=True, estimate_initial_angles=True,
                     initial=initial, weights=data.weights, max_nfev=max_nfev, nthread=nthread,
                     uncertainties=not keep_jacobian)  # fmt: skip
        result = _at_profile(result, params, data, nthread=nthread, keep_jacobian=keep_jacobian)
    out = _scored(result, params, data, added=added, seconds=time.perf_counter() - t0, start=start)
    return tested(out, data, nthread=nthread) if held_out else out


def with_prior_terms(result: Refit, *, reference: mujoco.MjSpec, priors: PriorWidths | None) -> Refit:
    """``result`` scored on the posterior of the MAP fits: the z-score of each of its physical
    parameters against the priors centred on ``reference``, and its cost with their squares."""
    fitted = result.spec
    z = {p.name: p.prior.z(p.value) for p in fit_parameters(fitted, reference=reference, priors=priors)
         if p.prior is not None and p.name.split("@")[0] not in EFFECTS}  # fmt: skip
    return replace(result, prior_z=z, cost=result.train.chi2 + sum(v * v for v in z.values()))


def searched(spec: mujoco.MjSpec, data: Data, *, added: Candidate | None, size: float | None,
             search: Sequence[tuple[str, str, float, float]], initial, nthread: int) -> mujoco.MjSpec:  # fmt: skip
    """A copy of ``spec`` with ``added`` (at ``size``) and every size of ``search`` and of ``added``
    line-searched (:func:`refit`'s docstring)."""
    base = spec.copy()
    brackets = list(search)
    if added is not None:
        lo, hi = added.typical
        inside = lo / 2.0 < size < 2.0 * hi
        brackets.append((added.effect, added.joint, *((size / 2.0, 2.0 * size) if inside else (lo / 2.0, 2.0 * hi))))
        add_effect(base, added.effect, float(size), joint=added.joint)
    for effect, joint, lo, hi in brackets:
        if EFFECTS[effect].signed:  # a sensor offset is smooth in its size: least squares alone
            continue
        best = line_search(base, data, effect, joint, lo, hi, initial=initial, nthread=nthread)
        add_effect(base, effect, best, joint=joint)
    return base


LINE_EVALUATIONS = 10  # golden-section steps: a bracket 120x wide in log size shrinks to +-2 %


def line_cost(spec: mujoco.MjSpec, data: Data, effect: str, joint: str, *,
              initial: Sequence[Mapping[str, tuple[float, ...]]], nthread: int = 1) -> Callable[[float], float]:  # fmt: skip
    """The train chi2 of ``spec`` with ``effect`` on ``joint`` at a size (a function of it), every
    window from ``initial``, the rest of the model held."""
    from identification.compare import simulate_experiments
    from identification.diagnosis.screen import data_residual

    def cost(v: float) -> float:
        s = spec.copy()
        add_effect(s, effect, float(v), joint=joint)
        r = data_residual(data.train, simulate_experiments(s, data.train, initial=initial, nthread=nthread),
                          data.floor)  # fmt: skip
        return float(r @ r)

    return cost


def line_search(spec: mujoco.MjSpec, data: Data, effect: str, joint: str, lo: float, hi: float, *,
                initial: Sequence[Mapping[str, tuple[float, float]]], nthread: int = 1) -> float:  # fmt: skip
    """The size of ``effect`` on ``joint`` in [lo, hi] (log scale, golden section) that lowers the
    train chi2 of ``spec`` most, every window from ``initial``, the rest of the model held; the
    current size if nothing in the bracket beats it."""
    cost = line_cost(spec, data, effect, joint, initial=initial, nthread=nthread)
    current = effect_value(spec, effect, joint=joint)
    a, b = math.log(lo), math.log(hi)
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = cost(math.exp(c)), cost(math.exp(d))
    for _ in range(LINE_EVALUATIONS - 2):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = cost(math.exp(c))
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = cost(math.exp(d))
    x, fx = (c, fc) if fc < fd else (d, fd)
    return float(math.exp(x)) if current <= 0 or fx < cost(current) else current


def start_combinations(spec: mujoco.MjSpec, start: mujoco.MjSpec) -> mujoco.MjSpec:
    """Copy of ``spec`` (its structure and effects) with the identifiable combinations of ``start``,
    compared with any backlash gap closed (identification.staged.gap_closed) as a fit of a rigid
    drive sees them; ``spec``'s timestep and effect shapes are kept (twin.shapes.copy_shapes).

    The combinations include the reference km, which the staged identification holds: the data fix
    only ratios to one common scale (identification.staged), and ``start``'s km sets that scale.
    A null whose MAP fit (the staged one could not run) moved the scale along that invariance (seed
    11's hidden static friction: every combination and km at 0.708x) then does not carry its scale
    into the candidates' refits, whose torque-valued sizes it would scale alike (the static
    friction accepted at 1.06e-3 N m, 0.708x the hidden 1.5e-3, at the true plant's train MSE)."""
    from identification.fitting import write_identifiable
    from identification.staged import gap_closed
    from twin.parameters import read_identifiable, read_parameters

    out = gap_closed(spec).copy()
    write_identifiable(out, read_identifiable(gap_closed(start)), read_parameters(out))
    for name, joint, value in effects_present(spec):
        if name == "backlash":
            add_effect(out, name, value, joint=joint)
    copy_shapes(spec, out)
    return out


STAGED_POLISH = 4
"""Iterations of the staged identification's last stage (every combination and effect on every run)
after its stages 1-3 (identification.staged.identify): the stages give the polish its start."""


def staged_refit(spec: mujoco.MjSpec, data: Data, *, reference: mujoco.MjSpec, added: Candidate | None = None,
                 size: float | None = None, max_nfev: int = 8, nthread: int = 1, keep_jacobian: bool = False,
                 search: Sequence[tuple[str, str, float, float]] = (), start: str = "",
                 initial: Sequence[Mapping[str, tuple[float, ...]]] | None = None, shapes: Sequence[str] = ()) -> Refit:  # fmt: skip
    """The refit of a model in the rotpend form (twin.parameters: the nine identifiable
    combinations): its staged identification from ``reference``'s combinations with ``spec``'s
    effects (and ``added``, its size line-searched first, see :func:`refit`), stages 1-3 then
    :data:`STAGED_POLISH` iterations of the polish. The stages fit the free swings (link 2's
    combinations), the motor steps (link 1's and the motor's) and the first second of the other
    runs before all together: from a model that a missing effect biased (with backlash hidden the
    nominal fit had P1 2x), a fit of everything at once stays in that basin; the stages decouple
    the combinations again. The polish starts from the better of the stages' end and ``spec``
    itself with the effects' searched sizes (:func:`own_start`). ``initial``: the train windows'
    states (a candidate's refit passes :func:`started_states`), for the line search and
    that second start; default: fitted here. ``shapes``: effect shapes the polish fits too. Every
    stage weighs each joint's residuals by its noise floor relative to the least noisy joint's
    (identification.diagnosis.noise.relative_weights), as the test scores them up to a factor
    (a rig whose two sensors differ would otherwise be fitted to one objective and tested on
    another). No priors: the combinations' moves from ``spec`` are in ``ratio``."""
    from identification.staged import gap_closed, identify
    from twin.parameters import read_identifiable

    t0 = time.perf_counter()
    start_spec = start_combinations(spec, reference)
    with collected_warnings():
        if initial is None:
            initial = estimated_initial(spec, data, nthread=nthread)
        base = searched(start_spec, data, added=added, size=size, search=search, initial=initial, nthread=nthread)
        own = own_start(spec, base, data, added=added, initial=initial, nthread=nthread)
        res = identify(base, list(data.train), initialize=False, groups=("swing", "step", "free", "polish"),
                       mirror=False, max_nfev=max_nfev, polish_nfev=STAGED_POLISH, nthread=nthread, quiet=True,
                       tables=False, stage_intervals=False, fresh_intervals=False, polish_start=own,
                       shapes=shapes, weights=relative_weights(data.floor))  # fmt: skip
        result = _staged_result(res, data, nthread=nthread, keep_jacobian=keep_jacobian, shapes=shapes)
    out = _scored(result, [], data, added=added, seconds=time.perf_counter() - t0, start=start)
    before, after = read_identifiable(gap_closed(start_spec)).as_dict(), read_identifiable(gap_closed(res.spec)).as_dict()
    key = added.label if added is not None else None
    fitted_in = [st.fit for st in res.stages if key in st.fit.stderr] if key else []
    return replace(out, parameters=after, ratio={n: v / before[n] for n, v in after.items() if before.get(n, 0) > 0},
                   value=effect_value(res.spec, added.effect, joint=added.joint) if added else math.nan,
                   stderr=float(fitted_in[-1].stderr[key]) if fitted_in else math.nan)  # fmt: skip


def own_start(spec: mujoco.MjSpec, base: mujoco.MjSpec, data: Data, *, added: Candidate | None,
              initial: Sequence[Mapping[str, tuple[float, ...]]], nthread: int = 1,
              ) -> tuple[mujoco.MjSpec, dict[str, Mapping]]:  # fmt: skip
    """The staged refit's second start for its polish (identification.staged.identify
    ``polish_start``): ``spec`` itself with every effect at ``base``'s (searched) size, ``added``
    at that size or at a twentieth of its range's low end (whichever fits the train windows
    better), and the train windows' states ``initial`` fitted on ``spec``. The polish then never
    starts above ``spec`` by more than what the added effect costs at a negligible size, so a
    candidate's refit does not end far above the null it extends."""
    own = spec.copy()
    for name, joint, value in effects_present(base):
        if added is None or (name, joint) != (added.effect, added.joint):
            add_effect(own, name, value, joint=joint)
    if added is not None:
        sizes = (effect_value(base, added.effect, joint=added.joint), added.typical[0] / 20.0)
        best = line_cost(own, data, added.effect, added.joint, initial=initial, nthread=nthread)
        add_effect(own, added.effect, min(sizes, key=best), joint=added.joint)
    return own, {e.name: dict(x) for e, x in zip(data.train, initial, strict=True)}


def _staged_result(res, data: Data, *, nthread: int, keep_jacobian: bool, shapes: Sequence[str] = ()) -> FitResult:
    """The fit to score a staged identification by: its last stage when that fitted every train
    run, else the runs' states fitted on its model; with ``keep_jacobian`` the Jacobian of every
    combination but the reference km, every effect and every state at its end point."""
    last = res.stages[-1].fit if res.stages else None
    whole = res.stages and res.stages[-1].experiments == tuple(e.name for e in data.train)
    if whole:
        last = profiled(last, data, nthread=nthread)
    if not keep_jacobian and whole:
        return last
    params = staged_parameters(res.spec, shapes=shapes)
    return fit(res.spec, data.train, params if keep_jacobian else [], estimate_initial=True,
               estimate_initial_angles=True, initial=last.initial if whole else None, weights=data.weights,
               max_nfev=0 if whole else 5, nthread=nthread, keep_jacobian=keep_jacobian)  # fmt: skip


def staged_parameters(spec: mujoco.MjSpec, *, shapes: Sequence[str] = ()) -> list[FitParameter]:
    """What a staged refit's polish fits, at ``spec``'s values: every positive combination but
    the reference km (identification.staged), every effect's size and the effect shapes ``shapes``."""
    from identification.fitting import IDENTIFIABLE, identifiable_parameters
    from twin.parameters import read_identifiable, read_parameters

    ident = read_identifiable(spec)
    params = list(identifiable_parameters([n for n in IDENTIFIABLE if n != "km" and getattr(ident, n) > 0], ident,
                                          prior=read_parameters(spec)))  # fmt: skip
    params += [effect_parameter(n, j, v, typical=EFFECTS[n].typical_range(j, spec)) for n, j, v in effects_present(spec)]
    return params + [shape_parameter(spec, label) for label in shapes]


def polished(refit: Refit, data: Data, *, reference: mujoco.MjSpec, priors: PriorWidths | None, max_nfev: int = 8,
             nthread: int = 2) -> Refit:  # fmt: skip
    """``refit``'s own structure fitted on ``data``'s train windows by least squares from its end
    point (its values, effect sizes and windows' states): of what a staged refit fits
    (:func:`staged_parameters`) for a model in the rotpend form scored without prior terms, else
    of the MAP fit's parameters (:func:`fit_parameters`, priors centred on ``reference``) with their
    prior rows, at the states best for them (:func:`profiled`) and with the Jacobian there; ``ratio`` from the
    model ``refit`` started from. Its cost is never above ``refit``'s: the fit resumes from its
    states (identification.fitting.fit ``resumed``) and its steps only lower the cost. Unlike a
    refit from ``refit``'s model, no stage starts elsewhere: within ``max_nfev`` iterations it moves
    toward the stationary point of that structure nearest ``refit``."""
    from identification.rig_parameters import in_rotpend_form

    t0 = time.perf_counter()
    spec = refit.spec
    staged = in_rotpend_form(spec) and not refit.prior_z
    params = staged_parameters(spec) if staged else fit_parameters(spec, reference=reference, priors=priors)
    with collected_warnings():
        result = fit(spec, data.train, params, estimate_initial=True, estimate_initial_angles=True,
                     initial=refit.initial, weights=data.weights, max_nfev=max_nfev, nthread=nthread,
                     uncertainties=False, resumed=True)  # fmt: skip
        result = _at_profile(result, params, data, nthread=nthread, keep_jacobian=True, resumed=True)
    out = _scored(result, params, data, added=None, seconds=time.perf_counter() - t0, start=f"{refit.start}, polished")
    return replace(out, ratio={n: q * refit.ratio.get(n, 1.0) for n, q in out.ratio.items()})


def states_fitted(spec: mujoco.MjSpec, data: Data, initial: Sequence[Mapping[str, tuple[float, ...]]], *,
                  nthread: int = 1) -> FitResult:  # fmt: skip
    """The train windows' initial states fitted on ``spec`` from ``initial``, its parameters held
    (identification.compare.INITIAL_ITERATIONS Gauss-Newton iterations, residuals in noise units)."""
    from identification.compare import INITIAL_ITERATIONS

    return fit(spec, data.train, [], estimate_initial=True, estimate_initial_angles=True, initial=initial,
               weights=data.weights, max_nfev=INITIAL_ITERATIONS, nthread=nthread, uncertainties=False)  # fmt: skip


def profiled(result: FitResult, data: Data, *, nthread: int = 1) -> FitResult:
    """``result`` with the train windows' initial states re-fitted on its model from its own, the
    parameters held (up to identification.compare.INITIAL_ITERATIONS iterations per window), when that
    lowers the data's chi2: its predictions, states, run costs and cost (the data's, weighted by
    ``data.weights``, plus its prior terms) then those of the new states, its Jacobian dropped.

    The states are nuisance parameters of the likelihood the test compares: its LR is of the
    profile likelihood, each fit at the states best for its parameters. A fit of the parameters and
    every window's state together stops on its iteration budget with the states short of that
    (four unknowns per window, each step damped by the one damping of the whole problem): on the
    demo's second joint refit the states re-fitted so lowered the train chi2 by a fifth, and the
    next round credited a refit of the same structure with that slack (LR 1563 over a null no
    worse on the held-out runs). Per window the re-fit is small: its Jacobian has the window's
    own four columns, each simulating that window alone."""
    from identification.diagnosis.screen import data_residual

    states = states_fitted(result.spec, data, result.initial, nthread=nthread)

    def chi2(preds) -> float:
        r = data_residual(data.train, preds, data.floor)
        return float(r @ r)

    if chi2(states.predictions) >= chi2(result.predictions):
        return result
    return replace(result, initial=states.initial, predictions=states.predictions, run_cost=states.run_cost,
                   cost=states.cost + 0.5 * sum(z * z for z in result.prior_z.values()), jacobian=None,
                   residual=None)  # fmt: skip


def without_added(result: Refit, data: Data, *, reference: mujoco.MjSpec, priors: PriorWidths | None,
                  nthread: int = 1) -> Refit:  # fmt: skip
    """``result``'s model with its added effect removed (size 0), every other value kept, its train
    windows' states re-fitted for it from ``result``'s (the parameters held, as :func:`profiled`)
    and its prior terms (if ``result`` has any) against the priors centred on ``reference``: a
    point of the model's own structure that a refit of the same budget as the candidate's reached,
    so the test can credit the effect only with what it adds to those parameters."""
    from identification.fitting import backlash_joints

    spec = result.spec
    add_effect(spec, result.added.effect, 0.0, joint=result.added.joint)  # type: ignore[union-attr]
    gapped = backlash_joints(spec)
    initial = [{j: v if j in gapped else tuple(v[:2]) for j, v in x.items()} for x in result.initial]
    with collected_warnings():
        states = states_fitted(spec, data, initial, nthread=nthread)
    train = score(data.train, states.predictions, data.floor)
    out = replace(result, added=None, value=math.nan, stderr=math.nan, effect_stderr={}, train=train, test=None,
                  cost=train.chi2, prior_z={}, xml=to_xml(spec), initial=tuple(states.initial), jacobian=None, residual=None,
                  effects=tuple((n, j, float(v)) for n, j, v in effects_present(spec)),
                  start=f"{result.start}, without {result.added.label}")  # type: ignore[union-attr]  # fmt: skip
    return with_prior_terms(out, reference=reference, priors=priors) if result.prior_z else out


def _at_profile(result: FitResult, params: Sequence[FitParameter], data: Data, *, nthread: int,
                keep_jacobian: bool, resumed: bool = False) -> FitResult:  # fmt: skip
    """:func:`profiled` ``result`` of a MAP fit of ``params``; with ``keep_jacobian`` its
    residuals, Jacobian and uncertainties at that point (its states as they are with ``resumed``,
    identification.fitting.fit)."""
    out = profiled(result, data, nthread=nthread)
    if not keep_jacobian:
        return out
    at = [replace(p, value=float(result.values[p.name])) for p in params]
    return fit(out.spec, data.train, at, estimate_initial=True, estimate_initial_angles=True, initial=out.initial,
               weights=data.weights, max_nfev=0, nthread=nthread, keep_jacobian=True, resumed=resumed)  # fmt: skip


def started_states(spec: mujoco.MjSpec, data: Data, *, added: Candidate, size: float,
                   initial: Sequence[Mapping[str, tuple[float, ...]]], nthread: int = 1,
                   ) -> tuple[Mapping[str, tuple[float, ...]], ...]:  # fmt: skip
    """The train windows' initial states of ``spec`` with ``added`` at ``size``, its parameters held,
    each window's the better of two fits: from ``initial`` (the null's states) and from the window's
    own readings (:func:`estimated_initial`, a backlash's play scanned across its gap), each then
    :func:`states_fitted`. The windows' states are separate unknowns, so the better one of each is
    a better start for all of them.

    The null's states were fitted to a model without the effect and took up part of it: on a
    backlash hidden at 0.03 rad (seed 12 of the slow matrix) the true model scores a train MSE of 48
    noise variances from them against 3.1 from the readings. The search's backlash refit from them
    (and from the null's combinations) ended at 0.0224 rad and 101 noise variances, from the
    better of each (and the reference's combinations) at 0.0297 rad and 51."""
    s = spec.copy()
    add_effect(s, added.effect, size, joint=added.joint)
    held = states_fitted(s, data, initial, nthread=nthread)
    fresh = states_fitted(s, data, estimated_initial(s, data, nthread=nthread), nthread=nthread)
    return tuple(a if ca <= cb else b for a, b, ca, cb in zip(held.initial, fresh.initial, held.run_cost,
                                                             fresh.run_cost, strict=True))  # fmt: skip


def estimated_initial(spec: mujoco.MjSpec, data: Data, *, nthread: int = 1) -> tuple[Mapping[str, tuple[float, float]], ...]:
    """Each train window's initial angles and velocities fitted on ``spec``, its parameters held
    (identification.compare.fitted_states, as every x0-fitted score)."""
    from identification.compare import fitted_states

    return tuple(fitted_states(spec, data.train, weights=data.weights, nthread=nthread)[0])


def _scored(result: FitResult, params: Sequence[FitParameter], data: Data, *, added: Candidate | None,
            seconds: float, start: str) -> Refit:  # fmt: skip
    fitted = result.spec
    key = added.label if added is not None else None
    rig = {p.name for p in params if p.name.split("@")[0] not in EFFECTS}
    train = score(data.train, result.predictions, data.floor)
    effects = tuple((n, j, float(v)) for n, j, v in effects_present(fitted))
    return Refit(
        added=added,
        value=float(result.values.get(key, math.nan)) if key else math.nan,
        stderr=float(result.stderr.get(key, math.nan)) if key else math.nan,
        effects=effects,
        parameters={n: float(v) for n, v in result.values.items() if n in rig},
        prior_z=dict(result.prior_z),
        ratio={p.name: float(result.values[p.name]) / p.value for p in params if p.name in rig and p.value > 0},
        train=train,
        cost=train.chi2 + sum(z * z for z in result.prior_z.values()),
        xml=to_xml(fitted),
        initial=tuple(result.initial),
        seconds=seconds,
        start=start,
        jacobian=result.jacobian,
        residual=result.residual,
        shapes=tuple((shape.label(joint), float(v)) for shape, joint, v in shapes_present(fitted)),
        timestep=float(fitted.option.timestep),
        effect_stderr={f"{n}@{j}": float(result.stderr[f"{n}@{j}"]) for n, j, _ in effects if f"{n}@{j}" in result.stderr},
    )
