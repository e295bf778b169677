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
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np
from mujoco import rollout

from identification.experiments import (
    Addresses,
    Experiment,
    addresses,
    apply_input_effects,
    apply_measurement_effects,
    compile_for,
    on_step_grid,
    prime_actuators,
    sample_outputs,
    schedule,
    step_controls,
)
from twin.errors import DatasetError, ModelError, ParameterError, show
from twin.mjwarnings import collected_warnings
from twin.parameters import (
    IdentifiableParameters,
    PhysicalParameters,
    read_identifiable,
    read_parameters,
    write_parameters,
)

ApplyFn = Callable[[mujoco.MjSpec, float], None]
ProgressFn = Callable[[int, float], None]

_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS
_FD_STEP = 1e-6  # forward-difference step, relative to each variable's scale
_VELOCITY_SCALE = 1.0  # rad/s, typical initial velocity
_VELOCITY_BOUND = 50.0  # rad/s
_ANGLE_SCALE = 0.01  # rad, typical error of a first reading (noise, quantization, release)
_ANGLE_BOUND = 0.5  # rad around the first reading
_PENALTY = 10.0  # rad (times the output's weight): an infeasible or diverged sample, far beyond any simulated error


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
    the parameters (in ``names`` order), then the initial-state variables.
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


# -- batched simulation --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Layout:
    """Where one experiment's free joints live in its compiled model."""

    qpos: tuple[tuple[int, ...], ...]  # per free output: the hinge's qpos address (+ its backlash's)
    dof: tuple[int, ...]
    act: tuple[int, ...]
    nsub: int


def _layout(model: mujoco.MjModel, exp: Experiment) -> _Layout:
    where = exp.source or exp.name
    adr = addresses(model, exp)
    nsub_f = exp.h / model.opt.timestep
    nsub = round(nsub_f)
    if abs(nsub_f - nsub) > 1e-6 or nsub < 1:
        raise ModelError(f"{where}: timestep {model.opt.timestep} s does not divide the sample period {exp.h} s")
    return _Layout(adr.qpos, adr.dof, adr.act, nsub)


@dataclass(frozen=True)
class _Row:
    """One rollout: experiment index, model, initial (angle, velocity) per free output."""

    exp: int
    model: mujoco.MjModel
    init: tuple[tuple[float, float], ...]


def _initial_state(
    row: _Row, exp: Experiment, where: _Layout | Addresses, data: mujoco.MjData, out: np.ndarray
) -> None:
    """Write ``row``'s initial angles and velocities (at ``where``'s addresses) and the actuator
    state ``exp``'s history leaves (identification.experiments.prime_actuators) into ``out`` as a
    full physics state of ``row.model`` (``data`` is scratch)."""
    mujoco.mj_resetData(row.model, data)
    for k, (angle, velocity) in enumerate(row.init):
        data.qpos[where.qpos[k][0]] = angle
        data.qvel[where.dof[k]] = velocity
    prime_actuators(row.model, data, exp, where.act)
    mujoco.mj_getState(row.model, data, out, _STATE)


class _Simulator:
    """Runs batches of (experiment, model, initial state) rows, one rollout call per model structure.

    Rows whose models share a size signature (same held joints and sizes) go into one
    ``mujoco.rollout`` call, shorter runs padded with their last command (the padded tail is
    simulated and dropped), so the ``nthread`` native threads share all of them.
    """

    def __init__(self, experiments: Sequence[Experiment], nthread: int) -> None:
        self.experiments = tuple(experiments)
        self.nthread = max(1, int(nthread))
        self.steps = 0
        self.seconds = 0.0  # wall time inside mujoco.rollout
        self.diverged = 0  # runs MuJoCo warned were unstable (twin.mjwarnings)
        self._datas: dict[tuple, list[mujoco.MjData]] = {}
        self._controls: dict[tuple, np.ndarray] = {}

    def group_key(self, row: _Row) -> tuple:
        exp = self.experiments[row.exp]
        m = row.model
        # the state size too: an actuator delay's history buffer grows by one sample when the delay
        # crosses a whole number of timesteps (a finite-difference step from exactly 0.02 s does)
        return (tuple(sorted(exp.fixed)), m.nq, m.nv, m.nu, m.na, m.nbody, m.njnt, m.nnumeric,
                mujoco.mj_stateSize(m, _STATE))

    def _control(self, row: _Row, lay: _Layout) -> np.ndarray:
        """Commands (N - 1, nu) as the motor sees them (input effects live in the numeric data)."""
        key = (row.exp, row.model.nu, lay.act, row.model.numeric_data.tobytes())
        if key not in self._controls:
            exp = self.experiments[row.exp]
            ctrl = np.zeros((len(exp.t) - 1, row.model.nu))
            for j, (name, aid) in enumerate(zip(exp.inputs, lay.act, strict=True)):
                if aid >= 0:
                    ctrl[:, aid] = apply_input_effects(row.model, name, exp.u[:-1, j])
            self._controls[key] = ctrl
        return self._controls[key]

    def run(self, rows: Sequence[_Row]) -> list[np.ndarray]:
        """Predicted y (N, ny) per row."""
        out: list[np.ndarray | None] = [None] * len(rows)
        groups: dict[tuple, list[int]] = {}
        for k, row in enumerate(rows):
            fast = on_step_grid(self.experiments[row.exp], row.model.opt.timestep)
            groups.setdefault((self.group_key(row), fast), []).append(k)
        for (key, regular), members in groups.items():
            run_group = self._run_group if regular else self._run_irregular
            for k, y in zip(members, run_group([rows[k] for k in members], key), strict=True):
                out[k] = y
        return out  # type: ignore[return-value]

    def _run_irregular(self, rows: Sequence[_Row], key: tuple) -> list[np.ndarray]:
        """Rows of irregular runs (or of a period that is no multiple of the timestep): simulated at their sample times on the model's own timestep
        (identification.experiments.schedule: inputs held, outputs read by Hermite interpolation)."""
        first = rows[0].model
        scheds = [schedule(self.experiments[r.exp].t, r.model.opt.timestep) for r in rows]
        addrs = [addresses(r.model, self.experiments[r.exp]) for r in rows]
        n = max(s.nstep for s in scheds)
        if key not in self._datas:
            self._datas[key] = [mujoco.MjData(first) for _ in range(self.nthread)]
        datas = self._datas[key]
        states0 = np.empty((len(rows), mujoco.mj_stateSize(first, _STATE)))
        controls = np.empty((len(rows), n, first.nu))
        for i, (row, adr, sched) in enumerate(zip(rows, addrs, scheds, strict=True)):
            exp = self.experiments[row.exp]
            _initial_state(row, exp, adr, datas[0], states0[i])
            controls[i] = step_controls(row.model, exp, adr, sched, n)
        models = [r.model for r in rows]
        t0 = time.perf_counter()
        with collected_warnings() as warned:
            if first.nu:
                states, _ = rollout.rollout(models, datas, states0, controls)
            else:
                states, _ = rollout.rollout(models, datas, states0, nstep=n)
        self.diverged += len(warned)
        self.seconds += time.perf_counter() - t0
        self.steps += len(rows) * n
        return [
            sample_outputs(r.model, self.experiments[r.exp], adr, sched,
                           np.vstack([states0[i][None], states[i, : sched.nstep]]))
            for i, (r, adr, sched) in enumerate(zip(rows, addrs, scheds, strict=True))
        ]  # fmt: skip

    def _run_group(self, rows: Sequence[_Row], key: tuple) -> list[np.ndarray]:
        first = rows[0].model
        layouts = [_layout(r.model, self.experiments[r.exp]) for r in rows]
        nsub = layouts[0].nsub
        if any(lay.nsub != nsub for lay in layouts):
            raise ModelError("fit: experiments of one model structure have different sample periods")
        n = max(len(self.experiments[r.exp].t) for r in rows)
        if key not in self._datas:
            self._datas[key] = [mujoco.MjData(first) for _ in range(self.nthread)]
        datas = self._datas[key]
        data = datas[0]
        states0 = np.empty((len(rows), mujoco.mj_stateSize(first, _STATE)))
        controls = np.empty((len(rows), (n - 1) * nsub, first.nu))
        for i, (row, lay) in enumerate(zip(rows, layouts, strict=True)):
            _initial_state(row, self.experiments[row.exp], lay, data, states0[i])
            ctrl = self._control(row, lay)
            if len(ctrl) < n - 1:  # pad with the last command; the tail is dropped below
                last = ctrl[-1:] if len(ctrl) else np.zeros((1, first.nu))
                ctrl = np.vstack([ctrl, np.repeat(last, n - 1 - len(ctrl), axis=0)])
            controls[i] = np.repeat(ctrl, nsub, axis=0)
        if n > 1:
            models = [r.model for r in rows]
            t0 = time.perf_counter()
            with collected_warnings() as warned:
                if first.nu:
                    states, _ = rollout.rollout(models, datas, states0, controls)
                else:
                    states, _ = rollout.rollout(models, datas, states0, nstep=(n - 1) * nsub)
            self.diverged += len(warned)
            self.seconds += time.perf_counter() - t0
            self.steps += len(rows) * (n - 1) * nsub
        out = []
        for i, (row, lay) in enumerate(zip(rows, layouts, strict=True)):
            exp = self.experiments[row.exp]
            ni = len(exp.t)
            traj = np.vstack([states0[i][None], states[i, nsub - 1 :: nsub][: ni - 1]]) if ni > 1 else states0[i][None]
            y = np.empty((ni, len(exp.outputs)))
            free = exp.free_outputs
            for col, name in enumerate(exp.outputs):
                if name in exp.fixed:
                    y[:, col] = exp.fixed[name]
                    continue
                angle = traj[:, 1 + np.array(lay.qpos[free.index(name)])].sum(axis=1)
                y[:, col] = apply_measurement_effects(row.model, name, angle)
            out.append(y)
        return out


def _fingerprint(model: mujoco.MjModel) -> bytes:
    """The compiled model as MJB bytes: equal bytes simulate bitwise equal trajectories."""
    buf = np.empty(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buf)
    return buf.tobytes()


# -- the fit -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _InitVar:
    """An initial-state decision variable: experiment, free output index, angle or velocity."""

    exp: int
    joint: int
    kind: str  # "angle" | "velocity"
    value: float
    lower: float
    upper: float
    scale: float


def _initial_guess(exp: Experiment, col: int) -> tuple[float, float]:
    """First angle and velocity of a measured signal from a quadratic fit over its first 10 samples."""
    k = min(10, len(exp.t))
    t = exp.t[:k] - exp.t[0]
    y = exp.y[:k, col]
    if k >= 3:
        c = np.polyfit(t, y, 2)
        return float(c[2]), float(c[1])
    return float(y[0]), float((y[-1] - y[0]) / max(t[-1], 1e-12))


def _init_vars(
    experiments: Sequence[Experiment],
    velocity: bool,
    angle: bool,
    start: Sequence[Mapping[str, tuple[float, float]] | None],
) -> list[_InitVar]:
    out = []
    for i, exp in enumerate(experiments):
        for k, name in enumerate(exp.free_outputs):
            a_data, v0 = _initial_guess(exp, exp.outputs.index(name))
            given = (start[i] or {}).get(name)
            a0 = a_data if given is None else float(given[0])
            v0 = v0 if given is None else float(given[1])
            if angle:
                out.append(_InitVar(i, k, "angle", a0, a_data - _ANGLE_BOUND, a_data + _ANGLE_BOUND, _ANGLE_SCALE))
            if velocity:
                v0 = float(np.clip(v0, -0.9 * _VELOCITY_BOUND, 0.9 * _VELOCITY_BOUND))
                out.append(_InitVar(i, k, "velocity", v0, -_VELOCITY_BOUND, _VELOCITY_BOUND, _VELOCITY_SCALE))
    return out


_LAMBDA0 = 1e-8  # initial Marquardt damping, relative to diag(J^T J): start at Gauss-Newton
_MAX_REJECTS = 12  # rejected trial steps in a row before giving up
_MAX_REJECTS_UPDATED = 2  # ... on a Broyden-updated Jacobian, before computing the true one
_RHO_MIN = 1e-4  # a trial is accepted when it achieves more than this share of its predicted decrease
_TRIAL_CHUNKS = 6  # a trial's runs are simulated in up to this many chunks, stopping once it is rejected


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
) -> FitResult:
    """Least-squares fit of ``parameters`` (and initial states) to the experiments' measured angles.

    Residuals: w_j (y_ij - y_hat_ij) for every sample i and free output j of every experiment
    (held outputs carry no information), stacked; ``weights`` maps output (joint) names to w_j
    (1/rad, default 1). Each experiment compiles its own model (held joints removed) from the
    candidate spec. With ``estimate_initial`` the initial velocity of each free joint of each
    experiment is fitted too, with ``estimate_initial_angles`` its initial angle as well (otherwise
    the first reading is used). ``initial`` gives per experiment {joint: (angle rad, velocity
    rad/s)} to start from (e.g. a previous ``FitResult.initial``); without it the start is the
    first reading and the slope of the first samples. The motor's filter state starts at 0, or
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
    experiments = tuple(experiments)
    parameters = tuple(parameters)
    if not experiments:
        raise DatasetError("fit: no experiments")
    names = [p.name for p in parameters]
    if len(set(names)) != len(names):
        raise ParameterError(f"fit: duplicate parameter names in {names}")
    weights = dict(weights or {})
    for name, w in weights.items():
        if not math.isfinite(w) or w < 0:
            raise ParameterError(f"fit: weight of {name} = {show(w)} must be finite and >= 0")
    bar = None
    if progress is True:
        from twin.progress import Progress

        bar = Progress("fit", total=max_nfev)
        progress = lambda _k, cost: bar.update(status=f"cost {cost:.4e}")  # noqa: E731
    elif progress is False:
        progress = None
    start_init = list(initial) if initial is not None else [None] * len(experiments)
    if len(start_init) != len(experiments):
        raise ValueError(f"fit: initial has {len(start_init)} entries for {len(experiments)} experiments")

    ivars = _init_vars(experiments, estimate_initial, estimate_initial_angles, start_init)
    npar, nvar = len(parameters), len(parameters) + len(ivars)
    x0 = np.array([p.value for p in parameters] + [v.value for v in ivars], dtype=float)
    lower = np.array([p.lower for p in parameters] + [v.lower for v in ivars])
    upper = np.array([p.upper for p in parameters] + [v.upper for v in ivars])
    scale = np.array([p.scale for p in parameters] + [v.scale for v in ivars])
    sim = _Simulator(experiments, nthread)
    wcols = [
        np.array([weights.get(n, 1.0) for n in e.outputs if n not in e.fixed], dtype=float) for e in experiments
    ]
    free_cols = [[e.outputs.index(n) for n in e.free_outputs] for e in experiments]
    sizes = [len(e.t) * len(fc) for e, fc in zip(experiments, free_cols, strict=True)]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    with_prior = [k for k, p in enumerate(parameters) if p.prior is not None]
    prior_mean = np.array([parameters[k].prior.mean for k in with_prior])  # type: ignore[union-attr]
    prior_sd = np.array([parameters[k].prior.sd for k in with_prior])  # type: ignore[union-attr]
    n_data = int(offsets[-1])
    if n_data + len(with_prior) <= nvar:
        raise DatasetError(f"fit: {n_data + len(with_prior)} residuals cannot determine {nvar} unknowns")
    if jacobian_every < 1:
        raise ParameterError(f"fit: jacobian_every = {show(jacobian_every)} must be >= 1")
    if keep_jacobian and not uncertainties:
        raise ParameterError("fit: keep_jacobian needs uncertainties (the end point's Jacobian)")

    def spec_at(theta: np.ndarray) -> mujoco.MjSpec:
        s = spec.copy()
        for p, v in zip(parameters, theta, strict=True):
            p.apply(s, float(v))
        return s

    def models_at(theta: np.ndarray) -> list[mujoco.MjModel] | None:
        try:
            s = spec_at(theta)
        except ParameterError:
            return None  # combination with no physical split (e.g. negative inertia): infeasible
        cache: dict[tuple, mujoco.MjModel] = {}
        out = []
        for e in experiments:
            key = tuple(sorted(e.fixed.items()))
            if key not in cache:
                try:
                    cache[key] = compile_for(s, e)
                except ModelError:
                    # a trial point MuJoCo cannot compile (a link too short for its geom): infeasible
                    # too, unless it is the start, which is the caller's model
                    if np.array_equal(theta, x0[:npar]):
                        raise
                    return None
            out.append(cache[key])
        return out

    def initial_at(x: np.ndarray) -> list[list[tuple[float, float]]]:
        init = []
        for i, e in enumerate(experiments):
            given = start_init[i] or {}
            init.append([tuple(map(float, given.get(n, (e.y[0, c], 0.0)))) for n, c in
                         zip(e.free_outputs, free_cols[i], strict=True)])  # fmt: skip
        for v, val in zip(ivars, x[npar:], strict=True):
            a, w = init[v.exp][v.joint]
            init[v.exp][v.joint] = (val, w) if v.kind == "angle" else (a, val)
        return init

    def residual_of(i: int, y_hat: np.ndarray) -> np.ndarray:
        e = experiments[i]
        c = free_cols[i]
        return ((e.y[:, c] - y_hat[:, c]) * wcols[i]).ravel()

    best = {"cost": math.inf, "x": x0.copy()}
    last: dict[str, object] = {"x": None, "run_cost": np.zeros(len(experiments))}
    counters = {"nfev": 0, "njev": 0}

    def run_residual(i: int, y_hat: np.ndarray) -> np.ndarray:
        r = residual_of(i, y_hat)
        penalty = _PENALTY * np.broadcast_to(wcols[i], y_hat[:, free_cols[i]].shape).ravel()
        return np.where(np.isfinite(r), r, penalty)

    def prior_residual(x: np.ndarray) -> np.ndarray:
        return (x[with_prior] - prior_mean) / prior_sd

    def simulated(models: list[mujoco.MjModel], init: list, bound: float,
                  total: float = 0.0) -> list[np.ndarray] | None:  # fmt: skip
        """Predictions of every run, or None once the runs simulated so far (in chunks, the ones the
        last full evaluation fitted worst first) cost more than ``bound``: each residual adds a
        square, so the whole cost can only be higher (``total``: the prior residuals' cost, counted
        from the start). On one thread a chunk is a sixth of the runs;
        on more, the runs of one model structure, which one rollout call shares among the threads
        as it would without a bound."""
        rows = [_Row(i, models[i], tuple(init[i])) for i in range(len(experiments))]
        if not math.isfinite(bound):
            return sim.run(rows)
        cost = np.asarray(last["run_cost"])
        if sim.nthread > 1:
            groups: dict[tuple, list[int]] = {}
            for i, row in enumerate(rows):
                groups.setdefault(sim.group_key(row), []).append(i)
            chunks = sorted(groups.values(), key=lambda g: -float(cost[g].sum()))
        else:
            order = np.argsort(-cost, kind="stable").tolist()
            size = -(-len(rows) // _TRIAL_CHUNKS)
            chunks = [order[lo : lo + size] for lo in range(0, len(rows), size)]
        preds: list[np.ndarray] = [None] * len(rows)  # type: ignore[list-item]
        for k, idx in enumerate(chunks):
            for i, y in zip(idx, sim.run([rows[i] for i in idx]), strict=True):
                preds[i] = y
                ri = run_residual(i, y)
                total += 0.5 * float(ri @ ri)
            if k + 1 < len(chunks) and total > bound:
                return None
        return preds

    def evaluate(
        x: np.ndarray, bound: float = math.inf
    ) -> tuple[np.ndarray, list[np.ndarray], list[mujoco.MjModel] | None] | None:
        """Residuals, predictions and models at ``x``; None (and nothing kept) when the cost of a
        trial exceeds ``bound`` before every run is simulated."""
        models = models_at(x[:npar])
        init = initial_at(x)
        counters["nfev"] += 1
        r_prior = prior_residual(x) if with_prior else None
        if models is None:
            preds = [np.full_like(e.y, np.nan) for e in experiments]
        else:
            preds = simulated(models, init, bound, 0.0 if r_prior is None else 0.5 * float(r_prior @ r_prior))
            if preds is None:
                return None
        parts = [run_residual(i, p) for i, p in enumerate(preds)]
        r = np.concatenate(parts if r_prior is None else [*parts, r_prior])
        cost = 0.5 * float(r @ r)
        if cost < best["cost"]:
            best["cost"], best["x"] = cost, x.copy()
        last.update(x=x.copy(), r=r, preds=preds, models=models, init=init,
                    run_cost=np.array([0.5 * float(p @ p) for p in parts]))  # fmt: skip
        return r, preds, models

    def trial(x: np.ndarray, bound: float) -> np.ndarray | None:
        out = evaluate(x, bound)
        return None if out is None else out[0]

    def jac(x: np.ndarray) -> np.ndarray:
        if last["x"] is None or not np.array_equal(last["x"], x):
            evaluate(x)
        r0 = last["r"]
        base_models = last["models"]
        init = last["init"]
        J = np.zeros((len(r0), nvar))  # type: ignore[arg-type]
        if base_models is None:
            return J  # infeasible point: no information (the solver never accepts one)
        base_prints = {id(m): _fingerprint(m) for m in base_models}  # type: ignore[union-attr]
        steps = _FD_STEP * scale
        steps = np.where(x + steps > upper, -steps, steps)
        rows: list[_Row] = []
        tags: list[tuple[int, int]] = []  # (variable, experiment)
        for j in range(npar):
            theta = x[:npar].copy()
            theta[j] += steps[j]
            models = models_at(theta)
            if models is None:
                steps[j] = -steps[j]
                theta[j] = x[j] + steps[j]
                models = models_at(theta)
            if models is None:
                continue  # infeasible on both sides: the column stays 0
            prints: dict[int, bytes] = {}
            for i in range(len(experiments)):
                m = models[i]
                if id(m) not in prints:
                    prints[id(m)] = _fingerprint(m)
                if prints[id(m)] == base_prints[id(base_models[i])]:  # type: ignore[index]
                    continue  # the parameter does not reach this experiment's model: column 0
                rows.append(_Row(i, m, tuple(init[i])))  # type: ignore[index]
                tags.append((j, i))
        for k, v in enumerate(ivars):
            pert = list(init[v.exp])  # type: ignore[index]
            a, w = pert[v.joint]
            pert[v.joint] = (a + steps[npar + k], w) if v.kind == "angle" else (a, w + steps[npar + k])
            rows.append(_Row(v.exp, base_models[v.exp], tuple(pert)))  # type: ignore[index]
            tags.append((npar + k, v.exp))
        preds = sim.run(rows) if rows else []
        reach.clear()
        for j, i in tags:
            reach.setdefault(i, []).append(j)
        for (j, i), p in zip(tags, preds, strict=True):
            sl = slice(offsets[i], offsets[i + 1])
            col = (residual_of(i, p) - r0[sl]) / steps[j]  # type: ignore[index]
            J[sl, j] = np.where(np.isfinite(col), col, 0.0)
        for k, j in enumerate(with_prior):
            J[n_data + k, j] = 1.0 / prior_sd[k]
        counters["njev"] += 1
        return J

    reach: dict[int, list[int]] = {}  # experiment -> the variables its residuals depend on (last Jacobian)

    def broyden(J: np.ndarray, dz: np.ndarray, r_old: np.ndarray, r_new: np.ndarray) -> np.ndarray:
        blocks = [(slice(offsets[i], offsets[i + 1]), np.array(cols)) for i, cols in reach.items()]
        return _sparse_broyden(J, dz, r_new - r_old, blocks)

    interrupted = False
    message = ""
    x = np.clip(x0, lower, upper)
    J_last: np.ndarray | None = None  # Jacobian valid at the returned point (converged) or None
    computed: list[np.ndarray] = []  # the last finite-difference Jacobian (fresh_jacobian=False)

    def jac_kept(x: np.ndarray) -> np.ndarray:
        J = jac(x)
        computed[:] = [J]
        return J

    try:
        x, J_last, message = _levenberg_marquardt(
            x, trial, jac if fresh_jacobian else jac_kept, lower, upper, scale, max_iter=max_nfev, ftol=ftol,
            xtol=xtol, update=broyden if jacobian_every > 1 else None, jacobian_every=jacobian_every,
            on_iteration=progress,  # type: ignore[arg-type]
        )
    except KeyboardInterrupt:
        interrupted = True
        message = "interrupted: best point so far"
    finally:
        if bar is not None:
            bar.close()
    x_best = best["x"] if interrupted else x  # the solver only accepts steps that lower the cost
    if not np.array_equal(last["x"], x_best):
        evaluate(x_best)
    r, preds = np.asarray(last["r"]), last["preds"]
    dof = max(1, n_data - nvar)
    sigma = math.sqrt(float(r[:n_data] @ r[:n_data]) / dof)
    nan = float("nan")
    stderr = dict.fromkeys(names, nan)
    intervals = {n: (nan, nan) for n in names}
    correlation = np.full((npar, npar), nan)
    if uncertainties and not interrupted and (npar or keep_jacobian):
        if J_last is None:
            J_last = computed[0] if computed else jac(x_best)
        Js = J_last * scale  # in units of each variable's scale: J^T J is then well conditioned
        if with_prior:
            Sigma, half = _posterior(Js, n_data, sigma, scale)
        else:
            from mujoco.sysid import calculate_intervals  # loads matplotlib and scipy.optimize

            _, half = calculate_intervals([r], Js)
            half = half * scale
            Sigma = np.linalg.pinv(Js.T @ Js) * sigma**2 * np.outer(scale, scale)
        sd = np.sqrt(np.clip(np.diag(Sigma)[:npar], 0, None))
        with np.errstate(divide="ignore", invalid="ignore"):
            correlation = Sigma[:npar, :npar] / np.outer(sd, sd)
        for k, n in enumerate(names):
            stderr[n] = float(sd[k])
            intervals[n] = (float(x_best[k] - half[k]), float(x_best[k] + half[k]))
    init = initial_at(x_best)
    initial_out = tuple(
        {n: init[i][k] for k, n in enumerate(e.free_outputs)} for i, e in enumerate(experiments)
    )
    return FitResult(
        spec=spec_at(x_best[:npar]),
        names=tuple(names),
        values={n: float(v) for n, v in zip(names, x_best[:npar], strict=True)},
        start={p.name: p.value for p in parameters},
        stderr=stderr,
        intervals=intervals,
        correlation=correlation,
        cost=0.5 * float(r @ r),
        sigma=sigma,
        nfev=counters["nfev"],
        njev=counters["njev"],
        steps=sim.steps,
        predictions=tuple(preds),  # type: ignore[arg-type]
        initial=initial_out,
        interrupted=interrupted,
        message=message,
        physics_seconds=sim.seconds,
        diverged=sim.diverged,
        prior_z={parameters[k].name: parameters[k].prior.z(x_best[k]) for k in with_prior},  # type: ignore[union-attr]
        jacobian=J_last if keep_jacobian and not interrupted else None,
        residual=r.copy() if keep_jacobian and not interrupted else None,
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


def _sparse_broyden(
    J: np.ndarray, dz: np.ndarray, dr: np.ndarray, blocks: Sequence[tuple[slice, np.ndarray]]
) -> np.ndarray:
    """Schubert's sparse Broyden update: a copy of J (n, p) in which each block of rows (a slice,
    and the column indices it depends on) takes the least change that makes J[rows, cols] dz[cols]
    equal dr[rows], the observed residual change over the step dz (p,). Columns outside a block's
    list keep their exact zeros; a block whose columns did not move is left as it was."""
    J = J.copy()
    for rows, cols in blocks:
        s = dz[cols]
        ss = float(s @ s)
        if ss <= 0.0:
            continue
        block = J[rows][:, cols]
        J[rows, cols] = block + np.outer(dr[rows] - block @ s, s / ss)
    return J


def _levenberg_marquardt(
    x: np.ndarray,
    fun: Callable[[np.ndarray, float], np.ndarray | None],
    jac: Callable[[np.ndarray], np.ndarray],
    lower: np.ndarray,
    upper: np.ndarray,
    scale: np.ndarray,
    *,
    max_iter: int,
    ftol: float,
    xtol: float,
    update: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
    jacobian_every: int = 1,
    on_iteration: Callable[[int, float], None] | None = None,
) -> tuple[np.ndarray, np.ndarray | None, str]:
    """Bounded Levenberg-Marquardt on z = x / scale; returns (x, J at x if converged else None, message).

    Normal equations (J^T J + lambda D) dz = -J^T r with D = diag(J^T J) (Marquardt), solved on
    the (p, p) system: forming J^T J costs one BLAS product per iteration where an SVD of the
    tall J would cost several times more. A trial point is projected onto the bounds and accepted
    when it lowers the cost; lambda follows Nielsen's rule. A trial whose model diverges (MuJoCo
    warns about the unstable simulation) gets the penalty residual and is rejected.

    ``fun(x, bound)`` gives the residuals at x, or None when their cost is sure to exceed
    ``bound``, the cost a trial must stay below to be accepted: a trial the solver will reject is
    not simulated to the end, and one whose predicted change is no decrease not at all. Neither
    changes which steps are taken.

    With ``update`` (J_scaled, dz, r_old, r_new) -> J_scaled, ``jac`` is called on every
    ``jacobian_every``-th iteration only and ``update`` carries J over the accepted steps in
    between; an iteration on an updated J that finds no acceptable step in two trials, or meets
    the gradient test, recomputes J by ``jac`` first (and goes on from the damping it began with), and one whose step meets the ftol or xtol test makes the
    next iteration use ``jac``'s J: only steps on a true J stop the fit. The returned J is always
    one from ``jac``. ``on_iteration(k, cost)`` is called after the k-th iteration that took a step.
    """
    r = fun(x, math.inf)
    if r is None:
        raise RuntimeError("fit: the start point was not evaluated")
    cost = 0.5 * float(r @ r)
    lam, nu = _LAMBDA0, 2.0
    if max_iter < 1 or x.size == 0:
        return x, None, "no iterations"
    J: np.ndarray | None = None
    exact = False  # J is jac's at x (not an update)
    since = 0  # updated iterations since the last jac
    for iteration in range(1, max_iter + 1):
        if J is None:
            J, exact, since = jac(x) * scale, True, 0
        lam0 = lam
        while True:
            A = J.T @ J
            g = J.T @ r
            d = np.diag(A).copy()
            d = np.maximum(d, 1e-12 * max(float(d.max()), 1e-300))
            converged = float(np.max(np.abs(g) / np.sqrt(d))) <= 1e-12 * math.sqrt(max(2 * cost, 1e-300))
            accepted = False
            if not converged:
                for _reject in range(_MAX_REJECTS if exact else _MAX_REJECTS_UPDATED):
                    try:
                        dz = np.linalg.solve(A + lam * np.diag(d), -g)
                    except np.linalg.LinAlgError:
                        lam *= nu
                        nu *= 2
                        continue
                    x_new = np.clip(x + dz * scale, lower, upper)
                    dz = (x_new - x) / scale
                    predicted = -float(g @ dz + 0.5 * dz @ A @ dz)
                    # accepted iff rho > _RHO_MIN: a trial found to cost more than this bound is rejected
                    bound = (cost - _RHO_MIN * predicted) * (1.0 + 1e-9)
                    r_new = fun(x_new, bound) if predicted > 0 else None
                    cost_new = 0.5 * float(r_new @ r_new) if r_new is not None else math.inf
                    rho = (cost - cost_new) / predicted if predicted > 0 else -1.0
                    if rho > _RHO_MIN and cost_new < cost:
                        lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                        nu = 2.0
                        accepted = True
                        break
                    lam *= nu
                    nu *= 2.0
            if accepted or exact:
                break
            # the updated J failed: the true one decides, from the damping the iteration began with
            J, exact, since = jac(x) * scale, True, 0
            lam, nu = lam0, 2.0
        if converged:
            return x, J / scale, "converged: gradient"
        if not accepted:
            return x, J / scale, "converged: no step lowers the cost"
        if on_iteration is not None:
            on_iteration(iteration, cost_new)
        small_f = cost - cost_new <= ftol * cost_new
        small_x = float(np.linalg.norm(dz)) <= xtol * (float(np.linalg.norm(x / scale)) + xtol)
        if (small_f or small_x) and exact:
            return x_new, J / scale, "converged: " + ("cost change below ftol" if small_f else "step below xtol")
        if update is not None and since + 1 < jacobian_every and not (small_f or small_x):
            J, exact, since = update(J, dz, r, r_new), False, since + 1  # type: ignore[arg-type]
        else:
            J = None  # a small step on an updated J is no sign of convergence: the true J decides
        x, r, cost = x_new, r_new, cost_new
    return x, None, "maximum number of iterations reached"


def read_start(spec: mujoco.MjSpec) -> tuple[IdentifiableParameters, PhysicalParameters]:
    """The combinations in ``spec`` and its physical parameters (the natural mass prior)."""
    phys = read_parameters(spec)
    return phys.identifiable(), phys
