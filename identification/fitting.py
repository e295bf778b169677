"""Generic least-squares fitting of MJCF parameters to measured angles, over MuJoCo rollouts.

A :class:`FitParameter` names one scalar, its start, bounds, typical magnitude and how to write it
into an ``MjSpec``. :func:`fit` minimizes the stacked angle residuals y - y_hat of a set of
experiments by a bounded Levenberg-Marquardt in the variables divided by their ``scale``,
optionally estimating each experiment's unknown initial state (velocities of the free joints, and
optionally their angles). The finite-difference Jacobian is computed in one ``mujoco.rollout``
call per model structure: the batch holds one model per perturbed parameter and experiment (runs
of different length padded to the longest) plus the base model for the perturbed initial states,
so the 2 threads run every perturbation in native code. A perturbation that leaves an
experiment's compiled model bitwise unchanged (a link-1 parameter on a free swing with link 1
held) is not simulated: its column is exactly zero.

Why our own solver and not ``scipy.optimize.least_squares``: its trust-region reflective method
takes an SVD of the tall Jacobian (tens of thousands of rows) on every iteration, which cost a
fifth of the identification's time; the normal equations of the (p, p) system need one BLAS
product. With good start values from the earlier stages a few Gauss-Newton-like steps suffice.

Why not ``mujoco.sysid.optimize``: it builds one model per ``ModelSequences`` and rolls out all
sequences of a group on that model, with a fixed initial state per sequence. Here (1) a held
joint changes the model structure per experiment (``compile_for`` removes it exactly), so each
experiment compiles its own model from the same candidate spec; (2) the unknown initial velocities
(and angles) of every experiment are decision variables whose Jacobian columns touch only that
experiment's residuals - in ``optimize`` they would have to become spec parameters and every one
of them would re-run every sequence; (3) the fit is in identifiable combinations written through
a stated mass prior, which needs one modifier seeing all combinations at once; (4) we want the
best point kept on Ctrl-C and progress per iteration. What does fit is reused:
``mujoco.sysid.calculate_intervals`` gives the covariance and the 95 % half-widths from the
Jacobian at the optimum (eigen-decomposition of J^T J, s^2 = r^T r / (n - p), Student t).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from identification.experiments import (
    Experiment,
)
from identification.levenberg_marquardt import levenberg_marquardt
from identification.objective import Objective, init_vars
from identification.per_run import per_run_fit
from twin.errors import DatasetError, ParameterError, show
from twin.parameters import (
    IdentifiableParameters,
    PhysicalParameters,
    read_identifiable,
    read_parameters,
    write_parameters,
)
from twin.rig import BACKLASH_SUFFIX

ApplyFn = Callable[[mujoco.MjSpec, float], None]
ProgressFn = Callable[[int, float], None]



@dataclass(frozen=True)
class Prior:
    """A Gaussian prior on one parameter: ``mean`` and standard deviation ``sd`` (its units).

    :func:`fit` adds the residual (value - mean) / sd per parameter that carries one, so that with
    the data residuals in units of the noise (``weights`` = 1 / noise sd) the fit is the MAP point.
    """

    mean: float
    sd: float

    def __post_init__(self) -> None:
        for what in ("mean", "sd"):
            v = getattr(self, what)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ParameterError(f"prior: {what} = {show(v)} is not a finite number")
        if self.sd <= 0:
            raise ParameterError(f"prior: sd = {show(self.sd)} must be > 0")

    def z(self, value: float) -> float:
        """(value - mean) / sd: how many standard deviations ``value`` lies from the prior mean."""
        return (float(value) - self.mean) / self.sd


@dataclass(frozen=True)
class FitParameter:
    """One scalar to fit: start ``value`` within [lower, upper], typical magnitude ``scale``.

    ``apply(spec, value)`` writes the value into ``spec`` in place. ``unit`` is for tables only.
    ``prior`` (optional) adds a prior residual to the fit (:class:`Prior`).
    """

    name: str
    value: float
    lower: float
    upper: float
    scale: float
    apply: ApplyFn = field(repr=False, compare=False)
    unit: str = ""
    prior: Prior | None = None

    def __post_init__(self) -> None:
        if not self.name:
            raise ParameterError("fit parameter: empty name")
        for what in ("value", "lower", "upper", "scale"):
            v = getattr(self, what)
            if not isinstance(v, (int, float)) or math.isnan(v):
                raise ParameterError(f"fit parameter {self.name}: {what} = {show(v)} is not a number")
        if not math.isfinite(self.value) or not math.isfinite(self.scale) or self.scale <= 0:
            raise ParameterError(f"fit parameter {self.name}: value and scale must be finite, scale > 0")
        if not self.lower < self.upper:
            raise ParameterError(f"fit parameter {self.name}: lower {self.lower} must be < upper {self.upper}")
        if not self.lower <= self.value <= self.upper:
            raise ParameterError(
                f"fit parameter {self.name} = {self.value}: outside its bounds [{self.lower}, {self.upper}]"
            )
        if not callable(self.apply):
            raise ParameterError(f"fit parameter {self.name}: apply is not callable")
        if self.prior is not None and not isinstance(self.prior, Prior):
            raise ParameterError(f"fit parameter {self.name}: prior {self.prior!r} is not a Prior")


@dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit`.

    ``values``, ``stderr`` and ``intervals`` (95 % (lo, hi)) are keyed by parameter name, in the
    units of each parameter; ``correlation`` is (p, p) in the order of ``names``. Uncertainties are
    marginal over the estimated initial states and NaN when the fit was interrupted. ``cost`` is
    0.5 sum r^2 of the weighted residuals, ``sigma`` the residual standard deviation. ``predictions``
    holds y_hat (N_i, ny) per experiment, ``initial`` the initial state used per experiment
    ({joint: (angle rad, velocity rad/s)}). ``diverged`` counts the simulations (trial points,
    Jacobian columns) MuJoCo warned were unstable: their residuals got the penalty, the solver
    rejected them, and the warnings were collected (twin.mjwarnings), not printed. ``prior_z``
    holds (value - mean) / sd for each parameter with a prior; ``cost`` then includes the prior
    residuals and ``sigma`` is the data residuals' alone. With ``keep_jacobian``, ``residual``
    (n_data + n_prior,) holds the weighted residuals at the returned point (data, then priors) and
    ``jacobian`` (n_data + n_prior, n_parameters + n_initial) their derivatives with respect to
    the parameters (in ``names`` order), then the initial-state variables. ``run_cost`` holds each
    experiment's share of ``cost`` (0.5 sum r^2 of its data residuals, diverged samples at the
    penalty; no prior residuals).
    """

    spec: mujoco.MjSpec = field(repr=False)
    names: tuple[str, ...]
    values: Mapping[str, float]
    start: Mapping[str, float]
    stderr: Mapping[str, float]
    intervals: Mapping[str, tuple[float, float]]
    correlation: np.ndarray = field(repr=False)
    cost: float
    sigma: float
    nfev: int
    njev: int
    steps: int
    predictions: tuple[np.ndarray, ...] = field(repr=False)
    initial: tuple[Mapping[str, tuple[float, float]], ...] = field(repr=False)
    interrupted: bool = False
    message: str = ""
    physics_seconds: float = 0.0
    diverged: int = 0
    prior_z: Mapping[str, float] = field(default_factory=dict)
    jacobian: np.ndarray | None = field(default=None, repr=False)
    residual: np.ndarray | None = field(default=None, repr=False)
    run_cost: tuple[float, ...] = field(default=(), repr=False)

    def strong_correlations(self, threshold: float = 0.9) -> list[tuple[str, str, float]]:
        """Pairs of fitted parameters with |rho| > threshold."""
        out = []
        for i in range(len(self.names)):
            for j in range(i + 1, len(self.names)):
                rho = float(self.correlation[i, j])
                if math.isfinite(rho) and abs(rho) > threshold:
                    out.append((self.names[i], self.names[j], rho))
        return out


# -- identifiable combinations -------------------------------------------------------------------

IDENTIFIABLE = ("P1", "P2", "P3", "g1", "g2", "b1", "b2", "km", "tau_e")
UNITS = {
    "P1": "kg m^2",
    "P2": "kg m^2",
    "P3": "kg m^2",
    "g1": "N m",
    "g2": "N m",
    "b1": "N m s/rad",
    "b2": "N m s/rad",
    "km": "N m",
    "tau_e": "s",
}
_MASS_MARGIN = 1.25  # a link's mass is raised to 1.25x the least one giving I >= 0 when the prior is too light


def split_identifiable(ident: IdentifiableParameters, prior: PhysicalParameters) -> PhysicalParameters:
    """(l1, m, c, I) for the combinations, with the masses of ``prior`` where they can be kept.

    The data fix only the combinations; a link's mass is a stated prior. When the prior mass would
    need a negative inertia about the COM (I = P - (m c)^2 / m < 0), the mass is raised to 1.25x the
    least mass with I = 0, which leaves the combinations and so the dynamics unchanged.
    """
    g = ident.g
    if ident.g2 <= 0 or ident.P3 <= 0:
        raise ParameterError(f"parameters g2 = {ident.g2:.4g}, P3 = {ident.P3:.4g}: must be > 0 to give l1")
    m2c2 = ident.g2 / g
    l1 = ident.P3 / m2c2
    m2 = max(prior.m2, _MASS_MARGIN * m2c2**2 / ident.P2)
    rest = ident.P1 - m2 * l1**2  # m1 c1^2 + I1
    if rest <= 0:
        raise ParameterError(
            f"parameter P1 = {ident.P1:.4g}: smaller than m2 l1^2 = {m2 * l1**2:.4g}, no positive inertia"
        )
    m1c1 = ident.g1 / g - m2 * l1
    m1 = max(prior.m1, _MASS_MARGIN * m1c1**2 / rest)
    return ident.to_physical(replace(prior, m1=m1, m2=m2))


def write_identifiable(spec: mujoco.MjSpec, ident: IdentifiableParameters, prior: PhysicalParameters) -> None:
    """Write the nine combinations into ``spec`` through :func:`split_identifiable`."""
    write_parameters(spec, split_identifiable(ident, prior))


def _identifiable_apply(name: str, prior: PhysicalParameters) -> ApplyFn:
    def apply(spec: mujoco.MjSpec, value: float) -> None:
        ident = replace(read_identifiable(spec), **{name: float(value)})
        write_identifiable(spec, ident, prior)

    apply.__name__ = f"apply_{name}"
    return apply


def identifiable_parameter(
    name: str,
    value: float,
    *,
    prior: PhysicalParameters,
    lower: float | None = None,
    upper: float | None = None,
    scale: float | None = None,
    span: float = 100.0,
) -> FitParameter:
    """A FitParameter for one combination (P1 ... tau_e), written through ``prior``'s mass split.

    Default bounds: [value / span, value * span] (damping b1, b2 down to 0); default scale: value.
    """
    if name not in IDENTIFIABLE:
        raise ParameterError(f"fit parameter {name!r}: not one of {', '.join(IDENTIFIABLE)}")
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise ParameterError(f"fit parameter {name} = {show(value)}: start must be > 0")
    lo = lower if lower is not None else (0.0 if name in ("b1", "b2") else value / span)
    hi = upper if upper is not None else value * span
    return FitParameter(
        name=name,
        value=value,
        lower=lo,
        upper=hi,
        scale=scale if scale is not None else value,
        apply=_identifiable_apply(name, prior),
        unit=UNITS[name],
    )


def identifiable_parameters(
    names: Sequence[str],
    start: IdentifiableParameters,
    *,
    prior: PhysicalParameters,
    span: float = 100.0,
) -> tuple[FitParameter, ...]:
    """FitParameters for the named combinations, starting at ``start``."""
    values = start.as_dict()
    return tuple(identifiable_parameter(n, values[n], prior=prior, span=span) for n in names)


# -- the fit -------------------------------------------------------------------------------------


def fit(
    spec: mujoco.MjSpec,
    experiments: Sequence[Experiment],
    parameters: Sequence[FitParameter],
    *,
    estimate_initial: bool = True,
    estimate_initial_angles: bool = False,
    initial: Sequence[Mapping[str, tuple[float, float]] | None] | None = None,
    weights: Mapping[str, float] | None = None,
    max_nfev: int = 30,
    ftol: float = 1e-8,
    xtol: float = 1e-8,
    progress: ProgressFn | bool | None = None,
    nthread: int = 2,
    uncertainties: bool = True,
    jacobian_every: int = 3,
    fresh_jacobian: bool = True,
    keep_jacobian: bool = False,
    scan_plays: bool = False,
    resumed: bool = False,
) -> FitResult:
    """Least-squares fit of ``parameters`` (and initial states) to the experiments' measured angles.

    Residuals: w_j (y_ij - y_hat_ij) for every sample i and free output j of every experiment
    (held outputs carry no information), stacked; ``weights`` maps output (joint) names to w_j
    (1/rad, default 1). Each experiment compiles its own model (held joints removed) from the
    candidate spec. With ``estimate_initial`` the initial velocity of each free joint of each
    experiment is fitted too, with ``estimate_initial_angles`` its initial angle as well (otherwise
    the first reading is used); with the angles, for a joint with a backlash, where the link sits
    in the gap too (identification.experiments.set_output_state). ``initial`` gives per
    experiment {joint: (angle rad, velocity rad/s[, play])} to start from (e.g. a previous
    ``FitResult.initial``); without it the start is the first reading, the slope of the first
    samples and the play centred, or with ``scan_plays`` the play at the best of a grid across the
    gap (identification.objective.PLAY_GRID: the cost is multimodal in it). A given velocity
    starts inside 0.9 of its bound, where the solver can move it both ways, or with ``resumed`` (a
    fit resumed from another's end) where it is, so the fit starts at that fit's cost. The motor's filter
    state starts at 0, or
    where the run's ``history`` leaves it (a window of a longer run; the delay buffer too).

    Solver: bounded Levenberg-Marquardt in the variables divided by their ``scale``; the trial
    point is projected onto the bounds. ``max_nfev`` bounds the number of Jacobians (iterations);
    the fit stops when an accepted step lowers the cost by less than ``ftol`` times the cost or
    moves the scaled variables by less than ``xtol`` times their norm. The finite-difference
    Jacobian simulates a perturbed parameter only on the experiments whose compiled model it
    changes (a parameter of link 2 on a free swing, not b2 on a motor step with link 2 held);
    the other columns are exactly zero. ``progress``: a callable receives (iteration, cost) after
    each iteration that took a step; True shows them on stderr (twin.progress.Progress).

    ``uncertainties=False`` leaves standard errors, intervals and correlations NaN (the Jacobian at
    the end point they need costs one more iteration when the solver stopped on its budget).
    ``fresh_jacobian=False`` takes them from the last finite-difference Jacobian the solver
    computed instead (at most ``jacobian_every`` - 1 accepted steps before the end point, with the
    residuals at the end point), for fits whose uncertainties are only reported, not acted on:
    no extra simulation.

    ``jacobian_every=k`` > 1 computes the finite-difference Jacobian on every k-th iteration only
    and updates it in between by Schubert's sparse Broyden rule, run by run: each run's block of
    rows (its own initial-state columns and the parameters that reach its model) takes the rank-one
    correction that makes it reproduce that run's residual change over the step, so the block
    structure and the exact zeros stay. A step that fails on an updated Jacobian recomputes it by
    finite differences before the solver gives up. The updated iterations cost one simulation of
    the runs instead of one per variable.

    A parameter with a ``prior`` (:class:`Prior`) adds the residual (value - mean) / sd after the
    data residuals: with the data weighted by the noise (``weights`` = 1 / noise sd) the fit is the
    MAP point under Gaussian priors, its intervals the Laplace posterior's (:func:`_posterior`), and
    ``FitResult.prior_z`` gives each such parameter's z-score. Without priors nothing is added.

    ``keep_jacobian`` returns the residuals and the Jacobian at the end point (:class:`FitResult`;
    it needs ``uncertainties``), for a score test of a parameter the fit did not have.

    Ctrl-C during the fit stops it and returns the best point evaluated so far with
    ``interrupted=True`` (uncertainties NaN). ``spec`` itself is not modified.
    """
    experiments, parameters = tuple(experiments), tuple(parameters)
    weights = _checked(experiments, parameters, weights)
    start_init = list(initial) if initial is not None else [None] * len(experiments)
    if len(start_init) != len(experiments):
        raise ValueError(f"fit: initial has {len(start_init)} entries for {len(experiments)} experiments")
    ivars = init_vars(experiments, estimate_initial, estimate_initial_angles, start_init, play=backlash_joints(spec),
                      resumed=resumed)  # fmt: skip
    problem = Objective(spec, experiments, parameters, ivars, start_init, weights, nthread)
    if scan_plays:
        problem.start_plays()
    if jacobian_every < 1:
        raise ParameterError(f"fit: jacobian_every = {show(jacobian_every)} must be >= 1")
    if keep_jacobian and not uncertainties:
        raise ParameterError("fit: keep_jacobian needs uncertainties (the end point's Jacobian)")
    x, J_last, message, interrupted, computed = _solve(problem, progress, max_nfev=max_nfev, ftol=ftol, xtol=xtol,
                                                       jacobian_every=jacobian_every, fresh_jacobian=fresh_jacobian)  # fmt: skip
    x_best = problem.best_x if interrupted else x  # the solver only accepts steps that lower the cost
    if not np.array_equal(problem.last["x"], x_best):
        problem.evaluate(x_best)
    r = np.asarray(problem.last["r"])
    if uncertainties and not interrupted and (problem.npar or keep_jacobian):
        if J_last is None:
            J_last = computed[0] if computed else problem.jac(x_best)
        stderr, intervals, correlation, sigma = _uncertainty(problem, x_best, r, J_last)
    else:
        stderr, intervals, correlation, sigma = _no_uncertainty(problem, r)
    return _result(problem, x_best, r, stderr=stderr, intervals=intervals, correlation=correlation, sigma=sigma,
                   interrupted=interrupted, message=message,
                   J=J_last if keep_jacobian and not interrupted else None)  # fmt: skip


def backlash_joints(spec: mujoco.MjSpec) -> frozenset[str]:
    """The joints of ``spec`` with a backlash (twin.effects: a second hinge ``<joint>_backlash``)."""
    n = len(BACKLASH_SUFFIX)
    return frozenset(j.name[:-n] for j in spec.joints if j.name.endswith(BACKLASH_SUFFIX))


def _checked(experiments: Sequence[Experiment], parameters: Sequence[FitParameter],
             weights: Mapping[str, float] | None) -> dict[str, float]:  # fmt: skip
    """:func:`fit`'s experiments and parameters checked (some, unique names), its weights (each
    finite and >= 0) as a dict."""
    if not experiments:
        raise DatasetError("fit: no experiments")
    names = [p.name for p in parameters]
    if len(set(names)) != len(names):
        raise ParameterError(f"fit: duplicate parameter names in {names}")
    weights = dict(weights or {})
    for name, w in weights.items():
        if not math.isfinite(w) or w < 0:
            raise ParameterError(f"fit: weight of {name} = {show(w)} must be finite and >= 0")
    return weights


def _solve(problem: Objective, progress: ProgressFn | bool | None, *, max_nfev: int, ftol: float, xtol: float,
           jacobian_every: int, fresh_jacobian: bool) -> tuple[np.ndarray, np.ndarray | None, str, bool, list[np.ndarray]]:  # fmt: skip
    """Levenberg-Marquardt on ``problem`` from its start (:func:`fit`): the end point, the Jacobian
    valid there (converged) or None, the message, whether Ctrl-C stopped it, and the last
    finite-difference Jacobian (``fresh_jacobian=False``)."""
    bar = None
    if progress is True:
        from twin.progress import Progress

        bar = Progress("fit", total=max_nfev)
        progress = lambda _k, cost: bar.update(status=f"cost {cost:.4e}")  # noqa: E731
    elif progress is False:
        progress = None
    computed: list[np.ndarray] = []

    def jac_kept(x: np.ndarray) -> np.ndarray:
        J = problem.jac(x)
        computed[:] = [J]
        return J

    if not problem.npar:  # initial states only: a separate small problem per run
        try:
            x, message, interrupted = per_run_fit(problem, max_iter=max_nfev, ftol=ftol, xtol=xtol,
                                                  jacobian_every=jacobian_every, on_iteration=progress)  # fmt: skip
        finally:
            if bar is not None:
                bar.close()
        return x, None, message, interrupted, computed
    x = np.clip(problem.x0, problem.lower, problem.upper)
    try:
        x, J_last, message = levenberg_marquardt(
            x, problem.trial, problem.jac if fresh_jacobian else jac_kept, problem.lower, problem.upper, problem.scale,
            max_iter=max_nfev, ftol=ftol, xtol=xtol, update=problem.broyden if jacobian_every > 1 else None,
            jacobian_every=jacobian_every, on_iteration=progress,  # type: ignore[arg-type]
        )  # fmt: skip
    except KeyboardInterrupt:
        return x, None, "interrupted: best point so far", True, computed
    finally:
        if bar is not None:
            bar.close()
    return x, J_last, message, False, computed


def _no_uncertainty(problem: Objective, r: np.ndarray) -> tuple[dict, dict, np.ndarray, float]:
    """NaN standard errors, intervals and correlations, and the residual sd."""
    names = [p.name for p in problem.parameters]
    nan = float("nan")
    return (dict.fromkeys(names, nan), {n: (nan, nan) for n in names}, np.full((problem.npar, problem.npar), nan),
            _sigma(problem, r))  # fmt: skip


def _sigma(problem: Objective, r: np.ndarray) -> float:
    dof = max(1, problem.n_data - problem.nvar)
    return math.sqrt(float(r[: problem.n_data] @ r[: problem.n_data]) / dof)


def _uncertainty(problem: Objective, x_best: np.ndarray, r: np.ndarray,
                 J: np.ndarray) -> tuple[dict, dict, np.ndarray, float]:  # fmt: skip
    """Standard errors, 95 % intervals and correlations of the parameters from the Jacobian ``J``
    at ``x_best`` (the Laplace posterior under priors, else the least-squares covariance), and
    the residual sd."""
    sigma, scale = _sigma(problem, r), problem.scale
    Js = J * scale  # in units of each variable's scale: J^T J is then well conditioned
    if problem.with_prior:
        Sigma, half = _posterior(Js, problem.n_data, sigma, scale)
    else:
        from mujoco.sysid import calculate_intervals  # loads matplotlib and scipy.optimize

        _, half = calculate_intervals([r], Js)
        half = half * scale
        Sigma = np.linalg.pinv(Js.T @ Js) * sigma**2 * np.outer(scale, scale)
    npar = problem.npar
    sd = np.sqrt(np.clip(np.diag(Sigma)[:npar], 0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        correlation = Sigma[:npar, :npar] / np.outer(sd, sd)
    names = [p.name for p in problem.parameters]
    stderr = {n: float(sd[k]) for k, n in enumerate(names)}
    intervals = {n: (float(x_best[k] - half[k]), float(x_best[k] + half[k])) for k, n in enumerate(names)}
    return stderr, intervals, correlation, sigma


def _result(problem: Objective, x_best: np.ndarray, r: np.ndarray, *, stderr: dict, intervals: dict,
            correlation: np.ndarray, sigma: float, interrupted: bool, message: str,
            J: np.ndarray | None) -> FitResult:  # fmt: skip
    """The :class:`FitResult` of ``problem`` at ``x_best`` (its last evaluated point)."""
    params, npar = problem.parameters, problem.npar
    init = problem.initial_at(x_best)
    initial_out = tuple({n: init[i][k] for k, n in enumerate(e.free_outputs)} for i, e in enumerate(problem.experiments))
    return FitResult(
        spec=problem.spec_at(x_best[:npar]),
        names=tuple(p.name for p in params),
        values={p.name: float(v) for p, v in zip(params, x_best[:npar], strict=True)},
        start={p.name: p.value for p in params},
        stderr=stderr,
        intervals=intervals,
        correlation=correlation,
        cost=0.5 * float(r @ r),
        sigma=sigma,
        nfev=problem.nfev,
        njev=problem.njev,
        steps=problem.sim.steps,
        predictions=tuple(problem.last["preds"]),  # type: ignore[arg-type]
        initial=initial_out,
        interrupted=interrupted,
        message=message,
        physics_seconds=problem.sim.seconds,
        diverged=problem.sim.diverged,
        prior_z={params[k].name: params[k].prior.z(x_best[k]) for k in problem.with_prior},  # type: ignore[union-attr]
        jacobian=J,
        residual=r.copy() if J is not None else None,
        run_cost=tuple(float(c) for c in problem.last["run_cost"]),  # type: ignore[union-attr]
    )


_Z95 = 1.959963984540054  # two-sided 95 % quantile of the standard normal


def _posterior(Js: np.ndarray, n_data: int, sigma: float, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Covariance (in the variables' units) and 95 % half-widths of a MAP fit (Laplace approximation).

    ``Js`` (n_data + n_prior, nvar) is the Jacobian in scaled variables, the prior rows last. The
    posterior information is J_d^T J_d / s^2 + J_p^T J_p: the data rows are divided by the residual
    variance s^2 (= ``sigma``^2, 1 when the weights are 1 / noise sd and the model fits) so that the
    prior keeps its stated width whatever the weighting; the half-widths are normal quantiles.
    """
    Jd, Jp = Js[:n_data], Js[n_data:]
    info = Jd.T @ Jd / max(sigma, 1e-300) ** 2 + Jp.T @ Jp
    Sigma = np.linalg.pinv(info) * np.outer(scale, scale)
    half = _Z95 * np.sqrt(np.clip(np.diag(Sigma), 0, None))
    return Sigma, half


def read_start(spec: mujoco.MjSpec) -> tuple[IdentifiableParameters, PhysicalParameters]:
    """The combinations in ``spec`` and its physical parameters (the natural mass prior)."""
    phys = read_parameters(spec)
    return phys.identifiable(), phys
