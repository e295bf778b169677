"""The residual problem a fit minimizes, as a function of its variables: the batched simulation of
the experiments (one ``mujoco.rollout`` call per model structure) and :class:`Objective`, the
weighted residuals, their finite-difference Jacobian and its sparse Broyden update
(identification.fitting.fit solves it)."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from mujoco import rollout

from identification.experiments import (
    Addresses,
    Experiment,
    addresses,
    apply_input_effects,
    compile_for,
    on_step_grid,
    prime_actuators,
    readings_along,
    sample_outputs,
    schedule,
    set_output_state,
    step_controls,
)
from twin.errors import DatasetError, ModelError, ParameterError
from twin.mjwarnings import collected_warnings

if TYPE_CHECKING:
    from identification.fitting import FitParameter

_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS
FD_STEP = 1e-6  # forward-difference step, relative to each variable's scale
_VELOCITY_SCALE = 1.0  # rad/s, typical initial velocity
_VELOCITY_BOUND = 50.0  # rad/s
_ANGLE_SCALE = 0.01  # rad, typical error of a first reading (noise, quantization, release)
_ANGLE_BOUND = 0.5  # rad around the first reading
_PLAY_SCALE = 0.1  # fraction of a backlash's gap: where the link sits in it at a run's start
PENALTY = 10.0  # rad (times the output's weight): an infeasible or diverged sample, far beyond any simulated error
TRIAL_CHUNKS = 6  # a trial's runs are simulated in up to this many chunks, stopping once it is rejected
PLAY_GRID = 9
"""Points across a backlash's gap (-1 to 1, a quarter gap apart) a play's fit starts from the best of
(:meth:`Objective.start_plays`). Where the link sits in the gap decides whether and when the drive
takes it up, so a run's cost is multimodal in the play: from the centred start a window's fit fell
into a basin 20 noise variances above the true start's. A quarter gap resolves the basins of a
gap that the run's motion crosses at least once; the scan costs PLAY_GRID simulations of the runs."""


@dataclass(frozen=True)
class _Layout(Addresses):
    """Where one experiment's free joints live in its compiled model, and the timesteps per sample."""

    nsub: int = 1


def _layout(model: mujoco.MjModel, exp: Experiment) -> _Layout:
    where = exp.source or exp.name
    adr = addresses(model, exp)
    nsub_f = exp.h / model.opt.timestep
    nsub = round(nsub_f)
    if abs(nsub_f - nsub) > 1e-6 or nsub < 1:
        raise ModelError(f"{where}: timestep {model.opt.timestep} s does not divide the sample period {exp.h} s")
    return _Layout(adr.qpos, adr.dof, adr.act, adr.vel, adr.play, nsub=nsub)


@dataclass(frozen=True)
class Row:
    """One rollout: experiment index, model, initial (angle, velocity[, play]) per free output."""

    exp: int
    model: mujoco.MjModel
    init: tuple[tuple[float, ...], ...]


def _initial_state(
    row: Row, exp: Experiment, where: Addresses, data: mujoco.MjData, out: np.ndarray
) -> None:
    """Write ``row``'s initial output states (at ``where``'s addresses, the play of a backlash
    included: identification.experiments.set_output_state) and the actuator
    state ``exp``'s history leaves (identification.experiments.prime_actuators) into ``out`` as a
    full physics state of ``row.model`` (``data`` is scratch)."""
    mujoco.mj_resetData(row.model, data)
    for k, state in enumerate(row.init):
        set_output_state(row.model, data, where, k, state)
    prime_actuators(row.model, data, exp, where.act)
    mujoco.mj_getState(row.model, data, out, _STATE)


class Simulator:
    """Runs batches of (experiment, model, initial state) rows, one rollout call per model structure.

    Rows whose models share a size signature (same held joints and sizes) and whose runs have the
    same number of samples go into one ``mujoco.rollout`` call, so the ``nthread`` native threads
    share all of them. Runs of one length share a call rather than all runs of a structure padded
    to the longest: a multiple-shooting window of 0.5 s batched with 4 s runs would simulate 3.5 s
    of padding, and every row's trajectory is its own (bitwise the same in any batch).
    """

    def __init__(self, experiments: Sequence[Experiment], nthread: int) -> None:
        self.experiments = tuple(experiments)
        self.nthread = max(1, int(nthread))
        self.steps = 0
        self.seconds = 0.0  # wall time inside mujoco.rollout
        self.diverged = 0  # runs MuJoCo warned were unstable (twin.mjwarnings)
        self._datas: dict[tuple, list[mujoco.MjData]] = {}
        self._controls: dict[tuple, np.ndarray] = {}

    def group_key(self, row: Row) -> tuple:
        exp = self.experiments[row.exp]
        m = row.model
        # the state size too: an actuator delay's history buffer grows by one sample when the delay
        # crosses a whole number of timesteps (a finite-difference step from exactly 0.02 s does)
        return (tuple(sorted(exp.fixed)), m.nq, m.nv, m.nu, m.na, m.nbody, m.njnt, m.nnumeric,
                mujoco.mj_stateSize(m, _STATE))

    def _control(self, row: Row, lay: _Layout) -> np.ndarray:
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

    def run(self, rows: Sequence[Row]) -> list[np.ndarray]:
        """Predicted y (N, ny) per row."""
        out: list[np.ndarray | None] = [None] * len(rows)
        groups: dict[tuple, list[int]] = {}
        for k, row in enumerate(rows):
            exp = self.experiments[row.exp]
            fast = on_step_grid(exp, row.model.opt.timestep)
            groups.setdefault((self.group_key(row), fast, len(exp.t)), []).append(k)
        for (key, regular, _), members in groups.items():
            run_group = self._run_group if regular else self._run_irregular
            for k, y in zip(members, run_group([rows[k] for k in members], key), strict=True):
                out[k] = y
        return out  # type: ignore[return-value]

    def _run_irregular(self, rows: Sequence[Row], key: tuple) -> list[np.ndarray]:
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
        states = self._rollout([r.model for r in rows], datas, states0, controls, n)
        return [
            sample_outputs(r.model, self.experiments[r.exp], adr, sched,
                           np.vstack([states0[i][None], states[i, : sched.nstep]]))
            for i, (r, adr, sched) in enumerate(zip(rows, addrs, scheds, strict=True))
        ]  # fmt: skip

    def _rollout(self, models: list[mujoco.MjModel], datas: list[mujoco.MjData], states0: np.ndarray,
                 controls: np.ndarray, nstep: int) -> np.ndarray:  # fmt: skip
        """One ``mujoco.rollout`` call of ``nstep`` steps (the controls unused by a model without
        actuators), counted: its wall time, steps and the runs MuJoCo warned were unstable."""
        t0 = time.perf_counter()
        with collected_warnings() as warned:
            if models[0].nu:
                states, _ = rollout.rollout(models, datas, states0, controls)
            else:
                states, _ = rollout.rollout(models, datas, states0, nstep=nstep)
        self.diverged += len(warned)
        self.seconds += time.perf_counter() - t0
        self.steps += len(models) * nstep
        return states

    def _run_group(self, rows: Sequence[Row], key: tuple) -> list[np.ndarray]:
        first = rows[0].model
        layouts = [_layout(r.model, self.experiments[r.exp]) for r in rows]
        nsub = layouts[0].nsub
        if any(lay.nsub != nsub for lay in layouts):
            raise ModelError("fit: experiments of one model structure have different sample periods")
        n = len(self.experiments[rows[0].exp].t)  # every row's (Simulator.run groups by length)
        if key not in self._datas:
            self._datas[key] = [mujoco.MjData(first) for _ in range(self.nthread)]
        datas = self._datas[key]
        states0 = np.empty((len(rows), mujoco.mj_stateSize(first, _STATE)))
        controls = np.empty((len(rows), (n - 1) * nsub, first.nu))
        for i, (row, lay) in enumerate(zip(rows, layouts, strict=True)):
            _initial_state(row, self.experiments[row.exp], lay, datas[0], states0[i])
            controls[i] = np.repeat(self._control(row, lay), nsub, axis=0)
        if n > 1:
            states = self._rollout([r.model for r in rows], datas, states0, controls, (n - 1) * nsub)
        out = []
        for i, (row, lay) in enumerate(zip(rows, layouts, strict=True)):
            traj = np.vstack([states0[i][None], states[i, nsub - 1 :: nsub]]) if n > 1 else states0[i][None]
            out.append(readings_along(row.model, self.experiments[row.exp], lay.qpos, traj))
        return out


def fd_steps(x: np.ndarray, scale: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Forward-difference steps ``FD_STEP * scale`` for the variables ``x`` (all shape (n,)),
    each flipped to a backward step where the forward one would cross ``upper``."""
    steps = FD_STEP * scale
    return np.where(x + steps > upper, -steps, steps)


def fingerprint(model: mujoco.MjModel) -> bytes:
    """The compiled model as MJB bytes: equal bytes simulate bitwise equal trajectories."""
    buf = np.empty(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buf)
    return buf.tobytes()


@dataclass(frozen=True)
class InitVar:
    """An initial-state decision variable: experiment, free output index, angle or velocity."""

    exp: int
    joint: int
    kind: str  # "angle" | "velocity" | "play"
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


def started_velocity(v: float, *, resumed: bool = False) -> float:
    """An initial velocity (rad/s) as a fit starts from it: inside 0.9 of its bound, where the
    solver can still move it both ways; ``resumed`` (a fit's end that a fit resumes from, see
    identification.fitting.fit) where it is, inside the bound, so the fit starts at that fit's
    cost (the projected steps move a velocity on its bound inward)."""
    limit = (1.0 if resumed else 0.9) * _VELOCITY_BOUND
    return float(np.clip(v, -limit, limit))


def started_state(state: tuple[float, ...]) -> tuple[float, ...]:
    """An initial state (angle, velocity[, play]) as a fit starts from it (:func:`started_velocity`)."""
    return with_state(state, "velocity", started_velocity(state[1])) if len(state) > 1 else state


def init_vars(
    experiments: Sequence[Experiment],
    velocity: bool,
    angle: bool,
    start: Sequence[Mapping[str, tuple[float, ...]] | None],
    play: frozenset[str] = frozenset(),
    resumed: bool = False,
) -> list[InitVar]:
    """The initial-state variables: per experiment and free output its velocity (``velocity``),
    its angle (``angle``) and, with ``angle``, for an output in ``play`` (a joint with a backlash)
    where the link sits in the gap (identification.experiments.set_output_state); each from
    ``start`` when given, else from the first readings (the play centred; Objective.start_plays
    then scans it across the gap); a velocity inside 0.9 of its bound, a given one of a ``resumed``
    fit inside the bound (:func:`started_velocity`)."""
    out = []
    for i, exp in enumerate(experiments):
        for k, name in enumerate(exp.free_outputs):
            a_data, v0 = _initial_guess(exp, exp.outputs.index(name))
            given = (start[i] or {}).get(name)
            a0 = a_data if given is None else float(given[0])
            v0 = v0 if given is None else float(given[1])
            if angle:
                out.append(InitVar(i, k, "angle", a0, a_data - _ANGLE_BOUND, a_data + _ANGLE_BOUND, _ANGLE_SCALE))
            if velocity:
                v0 = started_velocity(v0, resumed=resumed and given is not None)
                out.append(InitVar(i, k, "velocity", v0, -_VELOCITY_BOUND, _VELOCITY_BOUND, _VELOCITY_SCALE))
            if angle and name in play:
                p0 = float(given[2]) if given is not None and len(given) > 2 else 0.0
                out.append(InitVar(i, k, "play", p0, -1.0, 1.0, _PLAY_SCALE))
    return out


_SLOT = {"angle": 0, "velocity": 1, "play": 2}


def with_state(state: tuple[float, ...], kind: str, value: float) -> tuple[float, ...]:
    """``state`` (angle, velocity[, play]) with its ``kind`` entry set to ``value``."""
    out = list(state) + [0.0] * (_SLOT[kind] + 1 - len(state))
    out[_SLOT[kind]] = value
    return tuple(out)


class Objective:
    """The weighted residuals of ``parameters`` and the initial states ``ivars`` on ``experiments``
    as a function of the variables x = (parameter values, initial-state values), with their
    bounds, scales, finite-difference Jacobian and sparse Broyden update (identification.fitting.fit).

    Residuals: per experiment its samples' weighted errors w_j (y - y_hat) of each free output
    (``weights`` by output name, default 1), then one (value - mean) / sd per parameter with a
    prior. A point with no model (no physical split, or one MuJoCo cannot compile) or a diverged
    simulation gets :data:`PENALTY` times the weight per sample. It keeps the best point evaluated
    (``best_cost``, ``best_x``), the last one (``last``), the evaluation counts and the simulator's.
    """

    def __init__(self, spec: mujoco.MjSpec, experiments: Sequence[Experiment], parameters: Sequence[FitParameter],
                 ivars: Sequence[InitVar], start_init: Sequence[Mapping[str, tuple[float, float]] | None],
                 weights: Mapping[str, float], nthread: int) -> None:  # fmt: skip
        self.spec, self.experiments, self.parameters, self.ivars = spec, tuple(experiments), tuple(parameters), tuple(ivars)
        self.start_init = list(start_init)
        self.npar = len(self.parameters)
        self.nvar = self.npar + len(self.ivars)
        both = [*self.parameters, *self.ivars]
        self.x0 = np.array([v.value for v in both], dtype=float)
        self.lower = np.array([v.lower for v in both])
        self.upper = np.array([v.upper for v in both])
        self.scale = np.array([v.scale for v in both])
        self.sim = Simulator(self.experiments, nthread)
        exps = self.experiments
        self.wcols = [np.array([weights.get(n, 1.0) for n in e.outputs if n not in e.fixed], dtype=float) for e in exps]
        self.free_cols = [[e.outputs.index(n) for n in e.free_outputs] for e in exps]
        sizes = [len(e.t) * len(fc) for e, fc in zip(exps, self.free_cols, strict=True)]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)])
        self.with_prior = [k for k, p in enumerate(self.parameters) if p.prior is not None]
        self.prior_mean = np.array([self.parameters[k].prior.mean for k in self.with_prior])  # type: ignore[union-attr]
        self.prior_sd = np.array([self.parameters[k].prior.sd for k in self.with_prior])  # type: ignore[union-attr]
        self.n_data = int(self.offsets[-1])
        if self.n_data + len(self.with_prior) <= self.nvar:
            raise DatasetError(f"fit: {self.n_data + len(self.with_prior)} residuals cannot determine {self.nvar} unknowns")
        self.best_cost, self.best_x = math.inf, self.x0.copy()
        self.last: dict[str, object] = {"x": None, "run_cost": np.zeros(len(exps))}
        self.nfev = self.njev = 0
        self.reach: dict[int, list[int]] = {}  # experiment -> the variables its residuals depend on (last Jacobian)
        self.run_variables: list[list[int]] = [[] for _ in exps]  # experiment -> its initial-state variables (in x)
        for k, v in enumerate(self.ivars):
            self.run_variables[v.exp].append(self.npar + k)

    def spec_at(self, theta: np.ndarray) -> mujoco.MjSpec:
        s = self.spec.copy()
        for p, v in zip(self.parameters, theta, strict=True):
            p.apply(s, float(v))
        return s

    def models_at(self, theta: np.ndarray) -> list[mujoco.MjModel] | None:
        """Each experiment's compiled model at parameter values ``theta``; None at an infeasible point."""
        try:
            s = self.spec_at(theta)
        except ParameterError:
            return None  # combination with no physical split (e.g. negative inertia): infeasible
        cache: dict[tuple, mujoco.MjModel] = {}
        out = []
        for e in self.experiments:
            key = tuple(sorted(e.fixed.items()))
            if key not in cache:
                try:
                    cache[key] = compile_for(s, e)
                except ModelError:
                    # a trial point MuJoCo cannot compile (a link too short for its geom): infeasible
                    # too, unless it is the start, which is the caller's model
                    if np.array_equal(theta, self.x0[: self.npar]):
                        raise
                    return None
            out.append(cache[key])
        return out

    def initial_at(self, x: np.ndarray) -> list[list[tuple[float, ...]]]:
        """Each experiment's (angle, velocity[, play]) per free output at ``x``."""
        return [self.initial_of(i, x) for i in range(len(self.experiments))]

    def initial_of(self, i: int, x: np.ndarray) -> list[tuple[float, ...]]:
        """Experiment ``i``'s (angle, velocity[, play]) per free output at ``x``."""
        e, given = self.experiments[i], self.start_init[i] or {}
        init = [tuple(map(float, given.get(n, (e.y[0, c], 0.0)))) for n, c in
                zip(e.free_outputs, self.free_cols[i], strict=True)]  # fmt: skip
        for k in self.run_variables[i]:
            v = self.ivars[k - self.npar]
            init[v.joint] = with_state(init[v.joint], v.kind, float(x[k]))
        return init

    def start_plays(self) -> None:
        """Each play variable without a given start (init_vars centres it) started at the best of
        :data:`PLAY_GRID` points across the gap, run by run (its own residual), the other
        variables at their starts; several plays of one run move together. Ties: the first point."""
        free = [k for k, v in enumerate(self.ivars) if v.kind == "play" and not self._play_given(v)]
        models = self.models_at(self.x0[: self.npar]) if free else None
        if models is None:
            return
        exps = sorted({self.ivars[k].exp for k in free})
        cols = self.npar + np.array(free)
        best = {i: (math.inf, 0.0) for i in exps}
        for p in np.linspace(-1.0, 1.0, PLAY_GRID):
            x = self.x0.copy()
            x[cols] = p
            init = self.initial_at(x)
            for i, y in zip(exps, self.sim.run([Row(i, models[i], tuple(init[i])) for i in exps]), strict=True):
                r = self.run_residual(i, y)
                best[i] = min(best[i], (float(r @ r), float(p)), key=lambda t: t[0])
        for k in free:
            self.x0[self.npar + k] = best[self.ivars[k].exp][1]

    def _play_given(self, v: InitVar) -> bool:
        name = self.experiments[v.exp].free_outputs[v.joint]
        return len((self.start_init[v.exp] or {}).get(name, ())) > 2

    def residual_of(self, i: int, y_hat: np.ndarray) -> np.ndarray:
        e, c = self.experiments[i], self.free_cols[i]
        return ((e.y[:, c] - y_hat[:, c]) * self.wcols[i]).ravel()

    def run_residual(self, i: int, y_hat: np.ndarray) -> np.ndarray:
        r = self.residual_of(i, y_hat)
        penalty = PENALTY * np.broadcast_to(self.wcols[i], y_hat[:, self.free_cols[i]].shape).ravel()
        return np.where(np.isfinite(r), r, penalty)

    def prior_residual(self, x: np.ndarray) -> np.ndarray:
        return (x[self.with_prior] - self.prior_mean) / self.prior_sd

    def simulated(self, models: list[mujoco.MjModel], init: list, bound: float,
                  total: float = 0.0) -> list[np.ndarray] | None:  # fmt: skip
        """Predictions of every run, or None once the runs simulated so far (in chunks, the ones the
        last full evaluation fitted worst first) cost more than ``bound``: each residual adds a
        square, so the whole cost can only be higher (``total``: the prior residuals' cost, counted
        from the start). On one thread a chunk is a sixth of the runs;
        on more, the runs of one model structure, which one rollout call shares among the threads
        as it would without a bound."""
        sim = self.sim
        rows = [Row(i, models[i], tuple(init[i])) for i in range(len(self.experiments))]
        if not math.isfinite(bound):
            return sim.run(rows)
        cost = np.asarray(self.last["run_cost"])
        if sim.nthread > 1:
            groups: dict[tuple, list[int]] = {}
            for i, row in enumerate(rows):
                groups.setdefault(sim.group_key(row), []).append(i)
            chunks = sorted(groups.values(), key=lambda g: -float(cost[g].sum()))
        else:
            order = np.argsort(-cost, kind="stable").tolist()
            size = -(-len(rows) // TRIAL_CHUNKS)
            chunks = [order[lo : lo + size] for lo in range(0, len(rows), size)]
        preds: list[np.ndarray] = [None] * len(rows)  # type: ignore[list-item]
        for k, idx in enumerate(chunks):
            for i, y in zip(idx, sim.run([rows[i] for i in idx]), strict=True):
                preds[i] = y
                ri = self.run_residual(i, y)
                total += 0.5 * float(ri @ ri)
            if k + 1 < len(chunks) and total > bound:
                return None
        return preds

    def evaluate(
        self, x: np.ndarray, bound: float = math.inf
    ) -> tuple[np.ndarray, list[np.ndarray], list[mujoco.MjModel] | None] | None:
        """Residuals, predictions and models at ``x``; None (and nothing kept) when the cost of a
        trial exceeds ``bound`` before every run is simulated."""
        models = self.models_at(x[: self.npar])
        init = self.initial_at(x)
        self.nfev += 1
        r_prior = self.prior_residual(x) if self.with_prior else None
        if models is None:
            preds = [np.full_like(e.y, np.nan) for e in self.experiments]
        else:
            preds = self.simulated(models, init, bound, 0.0 if r_prior is None else 0.5 * float(r_prior @ r_prior))
            if preds is None:
                return None
        return self.kept(x, preds, models, init, r_prior), preds, models

    def kept(self, x: np.ndarray, preds: list[np.ndarray], models: list[mujoco.MjModel] | None, init: list,
             r_prior: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """The residuals of the runs' predictions ``preds`` at ``x``, kept as the last point
        evaluated (and as the best if it is)."""
        parts = [self.run_residual(i, p) for i, p in enumerate(preds)]
        r = np.concatenate(parts if r_prior is None else [*parts, r_prior])
        cost = 0.5 * float(r @ r)
        if cost < self.best_cost:
            self.best_cost, self.best_x = cost, x.copy()
        self.last.update(x=x.copy(), r=r, preds=preds, models=models, init=init,
                         run_cost=np.array([0.5 * float(p @ p) for p in parts]))  # fmt: skip
        return r

    def trial(self, x: np.ndarray, bound: float) -> np.ndarray | None:
        out = self.evaluate(x, bound)
        return None if out is None else out[0]

    def _fd_rows(self, x: np.ndarray, steps: np.ndarray) -> tuple[list[Row], list[tuple[int, int]]]:
        """The perturbed simulations of a forward-difference Jacobian at ``x`` (the last point
        evaluated) and their (variable, experiment) tags: a parameter only on the experiments
        whose compiled model it changes, an initial state on its own experiment. A parameter
        infeasible on both sides gets none (its column stays 0); ``steps`` is flipped in place
        where the step goes to the other side."""
        npar, base_models, init = self.npar, self.last["models"], self.last["init"]
        base_prints = {id(m): fingerprint(m) for m in base_models}  # type: ignore[union-attr]
        rows: list[Row] = []
        tags: list[tuple[int, int]] = []
        for j in range(npar):
            theta = x[:npar].copy()
            theta[j] += steps[j]
            models = self.models_at(theta)
            if models is None:
                steps[j] = -steps[j]
                theta[j] = x[j] + steps[j]
                models = self.models_at(theta)
            if models is None:
                continue
            prints: dict[int, bytes] = {}
            for i in range(len(self.experiments)):
                m = models[i]
                if id(m) not in prints:
                    prints[id(m)] = fingerprint(m)
                if prints[id(m)] == base_prints[id(base_models[i])]:  # type: ignore[index]
                    continue  # the parameter does not reach this experiment's model: column 0
                rows.append(Row(i, m, tuple(init[i])))  # type: ignore[index]
                tags.append((j, i))
        for k, v in enumerate(self.ivars):
            pert = list(init[v.exp])  # type: ignore[index]
            value = pert[v.joint][_SLOT[v.kind]] if len(pert[v.joint]) > _SLOT[v.kind] else 0.0
            pert[v.joint] = with_state(pert[v.joint], v.kind, value + steps[npar + k])
            rows.append(Row(v.exp, base_models[v.exp], tuple(pert)))  # type: ignore[index]
            tags.append((npar + k, v.exp))
        return rows, tags

    def jac(self, x: np.ndarray) -> np.ndarray:
        """The forward-difference Jacobian (n_residuals, nvar) at ``x`` (zero at an infeasible point)."""
        if self.last["x"] is None or not np.array_equal(self.last["x"], x):
            self.evaluate(x)
        r0 = self.last["r"]
        J = np.zeros((len(r0), self.nvar))  # type: ignore[arg-type]
        if self.last["models"] is None:
            return J  # infeasible point: no information (the solver never accepts one)
        steps = fd_steps(x, self.scale, self.upper)
        rows, tags = self._fd_rows(x, steps)
        preds = self.sim.run(rows) if rows else []
        self.reach.clear()
        for j, i in tags:
            self.reach.setdefault(i, []).append(j)
        for (j, i), p in zip(tags, preds, strict=True):
            sl = slice(self.offsets[i], self.offsets[i + 1])
            col = (self.residual_of(i, p) - r0[sl]) / steps[j]  # type: ignore[index]
            J[sl, j] = np.where(np.isfinite(col), col, 0.0)
        for k, j in enumerate(self.with_prior):
            J[self.n_data + k, j] = 1.0 / self.prior_sd[k]
        self.njev += 1
        return J

    def broyden(self, J: np.ndarray, dz: np.ndarray, r_old: np.ndarray, r_new: np.ndarray) -> np.ndarray:
        """``J`` (scaled variables) carried over the step ``dz`` by the sparse Broyden rule, run by run."""
        blocks = [(slice(self.offsets[i], self.offsets[i + 1]), np.array(cols)) for i, cols in self.reach.items()]
        return sparse_broyden(J, dz, r_new - r_old, blocks)


def sparse_broyden(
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
