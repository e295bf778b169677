"""Experiments (one logged run each) and their simulation on a candidate model.

An :class:`Experiment` is data only: time, commands per actuator, measured angles per joint, which
joints were held, its kind and train/test split. :func:`predict` simulates it on an MjSpec. It is
generic over names: inputs are actuator names and outputs joint names of the MJCF, so another
rig's model works with its own column map.

Effects that are not rigid-body physics are stored in the MJCF as ``<custom><numeric>`` entries
and applied here, so a model file carries them with it:

- ``effect_deadband_<actuator>``: command dead band d (command units): u -> sign(u) max(|u| - d, 0);
- ``effect_offset_<joint>``: sensor offset (rad) added to the reading;
- ``effect_deadzone_<joint>``: "lo hi" (rad, of the wrapped angle in [0, 2 pi)): the reading is
  clamped to lo while the wrapped angle lies in [lo, hi], as the seed's sensors do (2.2).

Time: a run on a regular grid whose period is a whole number of physics timesteps is simulated
with its commands held for that many steps and read at every n-th step. A run with irregular
sample times (a real logger's jitter) is simulated at its recorded times (:func:`schedule`,
:func:`hold_on_steps`, :func:`read_at_samples`): the physics keeps the model's own timestep, and
the same batched ``mujoco.rollout`` call serves both.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
from mujoco import rollout

from twin.effects import command_effects, reading_effects
from twin.errors import DatasetError, ModelError
from twin.model import BACKLASH_SUFFIX, compile_spec, fix_joints
from twin.rig import FILTER_DYNAMICS

# An experiment's simulation reads states, never sensordata, and the rig is one kinematic tree (one
# constraint island at most): sensor evaluation and island discovery are skipped. The trajectories
# are bitwise the same (tests/test_effects.py, every library effect); a step with backlash
# and dry friction costs ~10% less.
_UNUSED_STAGES = int(mujoco.mjtDisableBit.mjDSBL_SENSOR | mujoco.mjtDisableBit.mjDSBL_ISLAND)

KINDS = ("free_swing", "step", "chirp", "sine", "sine_ramp", "waveform", "closed_loop", "other")
SPLITS = ("train", "test")


_REGULAR_RTOL = 1e-6  # relative spread of the steps of a regular grid (text rounding of t)
_ON_GRID = 1e-6  # physics steps: a sample time this close to a step boundary lies on it (rounding of t)


def is_regular(t: np.ndarray) -> bool:
    """True when the steps of ``t`` are one period (relative spread up to 1e-6, text rounding)."""
    dt = np.diff(t)
    return bool(dt[0] > 0 and np.allclose(dt, dt[0], rtol=_REGULAR_RTOL, atol=1e-9))


@dataclass(frozen=True)
class Experiment:
    """One run: t (N,) s, u (N, nu) commands, y (N, ny) measured angles (rad).

    ``inputs`` names the actuators (columns of u), ``outputs`` the joints (columns of y). ``fixed``
    maps held joints to their angle. ``controller`` holds the settings of the controller that ran a
    closed-loop record (None for open-loop runs).

    ``t`` is either a regular grid (``regular``; the sample period ``h`` is its step) or the
    recorded times of an irregular run, strictly increasing; such a run is simulated at those times
    and ``h`` is its nominal period: ``period`` if given (a dataset's ``h``), else the median step.
    ``resampled_from`` is the median step (s) of the recorded times of a run the loader resampled
    onto its regular grid (None if it was not); ``segment`` is (k, n) for the k-th of the n pieces
    a run with time gaps was split into (None for a whole run).

    ``history`` is (times (M,) s, commands (M, nu)) for a run cut out of a longer one (a window,
    identification.diagnosis.windows): the commands held before t[0], each from its time until the
    next, the last until t[0], strictly increasing times before t[0]. Its simulation starts the
    actuators where these commands leave them (:func:`prime_actuators`); None is a run from rest.
    """

    name: str
    kind: str
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    split: str = "train"
    inputs: tuple[str, ...] = ("motor",)
    outputs: tuple[str, ...] = ("theta1", "theta2")
    fixed: Mapping[str, float] = field(default_factory=dict)
    source: str = ""
    controller: Mapping[str, object] | None = None
    period: float | None = None
    resampled_from: float | None = None
    segment: tuple[int, int] | None = None
    history: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    regular: bool = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        where = self.source or self.name
        if self.kind not in KINDS:
            raise DatasetError(f"{where}: kind {self.kind!r} is not one of {', '.join(KINDS)}")
        if self.split not in SPLITS:
            raise DatasetError(f"{where}: split {self.split!r} is not one of {', '.join(SPLITS)}")
        n = len(self.t)
        if n < 2:
            raise DatasetError(f"{where}: needs at least two samples")
        if self.u.shape != (n, len(self.inputs)):
            raise DatasetError(f"{where}: u has shape {self.u.shape}, expected {(n, len(self.inputs))}")
        if self.y.shape != (n, len(self.outputs)):
            raise DatasetError(f"{where}: y has shape {self.y.shape}, expected {(n, len(self.outputs))}")
        dt = np.diff(self.t)
        if not np.all(dt > 0):
            raise DatasetError(f"{where}: time is not strictly increasing")
        if self.period is not None and not (math.isfinite(self.period) and self.period > 0):
            raise DatasetError(f"{where}: period {self.period!r} must be a positive number of s")
        if self.history is not None:
            object.__setattr__(self, "history", _checked_history(self.history, self, where))
        object.__setattr__(self, "regular", is_regular(self.t))

    @property
    def h(self) -> float:
        """Sample period in s: the grid's step, or the nominal period of an irregular run."""
        if self.regular:
            return float(self.t[1] - self.t[0])
        return float(self.period) if self.period is not None else float(np.median(np.diff(self.t)))

    @property
    def free_outputs(self) -> tuple[str, ...]:
        """Outputs whose joint moves during the run (not held)."""
        return tuple(name for name in self.outputs if name not in self.fixed)


def _checked_history(history: object, exp: Experiment, where: str) -> tuple[np.ndarray, np.ndarray]:
    """``history`` as float arrays (times (M,), commands (M, nu)); DatasetError unless valid."""
    if not isinstance(history, tuple) or len(history) != 2:
        raise DatasetError(f"{where}: history must be a pair (times, commands)")
    times, commands = (np.asarray(a, dtype=float) for a in history)
    if times.ndim != 1 or len(times) < 1:
        raise DatasetError(f"{where}: history times have shape {times.shape}, expected (M,) with M >= 1")
    if commands.shape != (len(times), len(exp.inputs)):
        raise DatasetError(
            f"{where}: history commands have shape {commands.shape}, expected {(len(times), len(exp.inputs))}"
        )
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(commands))):
        raise DatasetError(f"{where}: history holds a value that is not finite")
    if not np.all(np.diff(times) > 0):
        raise DatasetError(f"{where}: history times are not strictly increasing")
    if not times[-1] < exp.t[0]:
        raise DatasetError(f"{where}: history ends at {times[-1]:.6g} s, not before the run's start {exp.t[0]:.6g} s")
    return times, commands


def _numeric(model: mujoco.MjModel, name: str) -> np.ndarray | None:
    nid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if nid < 0:
        return None
    adr, size = int(model.numeric_adr[nid]), int(model.numeric_size[nid])
    return np.array(model.numeric_data[adr : adr + size])


def apply_input_effects(model: mujoco.MjModel, actuator: str, u: np.ndarray) -> np.ndarray:
    """Command as the motor sees it (the dead band); see :func:`twin.effects.command_effects`."""
    return command_effects(model, actuator, u)


def apply_measurement_effects(model: mujoco.MjModel, joint: str, theta: np.ndarray) -> np.ndarray:
    """Reading of a joint's sensor (dead zone, offset); see :func:`twin.effects.reading_effects`."""
    return reading_effects(model, joint, theta)


def prime_actuators(model: mujoco.MjModel, data: mujoco.MjData, exp: Experiment, act: Sequence[int]) -> None:
    """Leave the actuators of ``data`` as the commands held before ``exp`` (``exp.history``) leave
    them; nothing for a run without a history (it starts from rest).

    ``data`` is just reset: its time 0 is the run's first sample t[0], so a history time t_i enters
    as t_i - t[0] < 0. ``act`` holds the actuator id per input (-1: none). The commands pass through
    the input effects as during the run. An actuator with a history buffer (``actuator_history``
    nsample > 0: a delay) gets the samples the run's own rollout would have pushed: at the step
    times -nsample dt ... -dt, each the command held then (0 before the first history time, at
    rest). A filter-type actuator (:data:`twin.rig.FILTER_DYNAMICS`) gets the activation a first-order
    filter with its time constant (dynprm[0]) reaches from 0 over the command it acts on
    (:func:`_seen`, clamped to its ctrlrange), exactly (:func:`_filtered`). Other activations (a
    dcmotor's LuGre state) start at 0.
    """
    if exp.history is None:
        return
    times, commands = exp.history
    start = times - exp.t[0]
    clamp = not model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)
    for j, (name, aid) in enumerate(zip(exp.inputs, act, strict=True)):
        if aid < 0:
            continue
        u = apply_input_effects(model, name, commands[:, j])
        nsample = int(model.actuator_history[aid, 0])
        if nsample > 0:
            steps = -model.opt.timestep * np.arange(nsample, 0, -1, dtype=float)
            mujoco.mj_initCtrlHistory(model, data, aid, steps, _held_at(start, u, steps, model.opt.timestep)[:, None])
        if int(model.actuator_dyntype[aid]) in FILTER_DYNAMICS:
            knots, values = _seen(model, aid, start, u)
            if clamp and model.actuator_ctrllimited[aid]:
                values = np.clip(values, *model.actuator_ctrlrange[aid])
            tau = max(float(model.actuator_dynprm[aid, 0]), mujoco.mjMINVAL)
            data.act[model.actuator_actadr[aid]] = _filtered(knots, values, tau)


def _held_at(start: np.ndarray, u: np.ndarray, at: np.ndarray, dt: float) -> np.ndarray:
    """The command held at the physics step times ``at``: u[i] from start[i] until the next start,
    0 before start[0]; a start within 1e-6 steps ``dt`` after a step time counts as on it (rounding)."""
    held = np.searchsorted(start, at + _ON_GRID * dt, side="right") - 1
    return np.where(held >= 0, u[np.maximum(held, 0)], 0.0)


def _held_knots(start: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Knots up to time 0 of u[i] held from start[i] until the next start (the last until 0)."""
    a = np.minimum(start, 0.0)
    b = np.minimum(np.append(start[1:], 0.0), 0.0)
    return np.column_stack([a, b]).ravel(), np.repeat(u, 2)


def _seen(model: mujoco.MjModel, aid: int, start: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The command actuator ``aid`` acts on before time 0, as knots (times (K,) s ending at 0,
    values (K,)): piecewise linear between them, a jump as two knots at one time.

    Without a delay, the held commands. With one, what MuJoCo reads from the delay buffer at
    s - delay: the held command sampled at the physics steps -k dt, held from each sample
    (``interp`` 0) or linearly interpolated between them (cubic interpolation taken as linear).
    """
    delay = float(model.actuator_delay[aid])
    if delay <= 0:
        return _held_knots(start, u)
    dt = model.opt.timestep
    samples = -dt * np.arange(int(np.ceil((delay - start[0]) / dt)) + 2, 0, -1, dtype=float)
    values = _held_at(start, u, samples, dt)
    if int(model.actuator_history[aid, 1]) == 0:
        return _held_knots(samples + delay, values)
    knots = samples + delay
    before = knots < 0
    return np.append(knots[before], 0.0), np.append(values[before], np.interp(0.0, knots, values))


def _filtered(knots: np.ndarray, values: np.ndarray, tau: float) -> float:
    """State at time 0 of x' = (u - x) / tau from x = 0, u piecewise linear through ``knots`` (K,)
    s <= 0 and ``values`` (K,) (0 before the first knot).

    Exact: x(0) = int e^(s / tau) u(s) ds / tau, and over a segment [a, b] of length L and slope k
    that is u(a) (E_b - E_a) + k (E_b (L - tau) + E_a tau) with E = e^(s / tau) <= 1 (no overflow;
    a long past underflows to 0). For held commands (k = 0) it is the composition of the steps
    x <- u + (x - u) exp(-L / tau) per held interval.
    """
    a, b = knots[:-1], knots[1:]
    length = b - a
    slope = np.divide(np.diff(values), length, out=np.zeros_like(length), where=length > 0)
    ea, eb = np.exp(a / tau), np.exp(b / tau)
    return float(np.sum(values[:-1] * (eb - ea) + slope * (eb * (length - tau) + ea * tau)))


@dataclass(frozen=True)
class Addresses:
    """Where an experiment's free output joints and its inputs live in a compiled model."""

    qpos: tuple[tuple[int, ...], ...]  # per output joint: its qpos address and its backlash's
    dof: tuple[int, ...]
    act: tuple[int, ...]  # per input: actuator id
    vel: tuple[tuple[int, ...], ...] = ()  # per output joint: its dof address and its backlash's
    play: tuple[int, ...] = ()  # per output joint: its backlash hinge's joint id (-1: none)


def addresses(model: mujoco.MjModel, exp: Experiment) -> Addresses:
    """Resolve, by name, the qpos/dof addresses of ``exp``'s free outputs and its actuator ids."""
    qpos, dof, vel, play = [], [], [], []
    for name in exp.free_outputs:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise ModelError(f"{exp.source or exp.name}: model has no joint {name!r}")
        joints = [jid]
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name + BACKLASH_SUFFIX)
        if bid >= 0:
            joints.append(bid)
        play.append(int(bid))
        qpos.append(tuple(int(model.jnt_qposadr[j]) for j in joints))
        vel.append(tuple(int(model.jnt_dofadr[j]) for j in joints))
        dof.append(int(model.jnt_dofadr[jid]))
    acts = []
    for name in exp.inputs:
        aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        acts.append(aid)  # -1: actuator removed with a held joint; its command is ignored
    return Addresses(tuple(qpos), tuple(dof), tuple(acts), tuple(vel), tuple(play))


def set_output_state(model: mujoco.MjModel, data: mujoco.MjData, adr: Addresses, k: int,
                     state: Sequence[float]) -> None:  # fmt: skip
    """Write free output ``k``'s initial ``state`` into ``data``: (angle rad, velocity rad/s), or
    (angle, velocity, play) for a joint with a backlash. ``angle`` is the link's, what its sensor
    reads; ``play`` in [-1, 1] is where the link sits in the gap as a fraction of the gap (0:
    centred, +-1: against a stop), the rotor at angle - play * gap; rotor and link move at
    ``velocity``."""
    angle, velocity = float(state[0]), float(state[1])
    play = float(state[2]) if len(state) > 2 else 0.0
    q = adr.qpos[k]
    if play and len(q) > 1:
        offset = play * float(model.jnt_range[adr.play[k], 1])
        data.qpos[q[0]] = angle - offset
        data.qpos[q[1]] = offset
    else:
        data.qpos[q[0]] = angle
    data.qvel[adr.dof[k]] = velocity


def compile_for(spec: mujoco.MjSpec, exp: Experiment) -> mujoco.MjModel:
    """Compile ``spec`` with the experiment's held joints removed (exact, see fix_joints), for
    simulating it: sensors and island discovery are switched off (:data:`_UNUSED_STAGES`)."""
    if exp.fixed:
        spec = fix_joints(spec, exp.fixed)
    model = compile_spec(spec, source=exp.source or exp.name)
    model.opt.disableflags |= _UNUSED_STAGES
    return model


def on_step_grid(exp: Experiment, timestep: float) -> bool:
    """True when ``exp`` is regular with a period of a whole number of ``timestep``: the fast path
    (commands repeated per step, every n-th state read) simulates it."""
    if not exp.regular:
        return False
    nsub = exp.h / timestep
    return round(nsub) >= 1 and abs(nsub - round(nsub)) <= 1e-6


@dataclass(frozen=True)
class Schedule:
    """An irregular run on the physics grid of timestep ``dt`` (see :func:`schedule`).

    ``nstep`` physics steps are simulated from the first sample time; step j holds the input of
    sample ``held[j]``; sample k is read between the states ``left[k]`` and ``left[k] + 1``, at the
    fraction ``frac[k]`` in [0, 1) of that step (0: exactly at state ``left[k]``).
    """

    dt: float
    nstep: int
    held: np.ndarray  # (nstep,) int
    left: np.ndarray  # (N,) int
    frac: np.ndarray  # (N,) float


def schedule(t: np.ndarray, dt: float) -> Schedule:
    """Map the sample times ``t`` (N,) s of a run onto the physics steps of timestep ``dt``.

    Inputs are zero-order held from t_k to t_{k+1}: each physics step takes the input of the last
    sample at or before the step's start time. So the input switch times are quantized to the
    physics step: the command of sample k starts at the first step boundary at or after t_k, a
    delay delta_k in [0, dt) (none when t_k lies on the grid, as on a regular grid whose period is a
    whole number of steps), and a sample shorter than dt may never be applied. The applied input
    then differs from the exact hold by a pulse of height du_k (the change of command at sample k)
    and width delta_k: an impulse error of at most |B du_k| dt per switch (B the actuator's gain),
    which reaches the angle through the inverse inertia, growing at most like (t - t_k) / I
    until the swing turns (and bounded by 1 / (I w) for an oscillation at w). This error is first
    order in dt, unlike the 4th-order integration and read-out (:func:`read_at_samples`), so it
    dominates: for a smooth input it amounts to an input delay between 0 and dt, dt / 2 on average.
    Halving the model's timestep halves it.

    Sample times within 1e-6 steps of a step boundary count as on it (text rounding of t), so a
    regular grid given as times gives exactly the commands of the regular path.
    """
    r = (np.asarray(t, dtype=float) - float(t[0])) / dt
    near = np.round(r)
    on = np.abs(r - near) <= _ON_GRID
    left = np.where(on, near, np.floor(r)).astype(np.int64)
    frac = np.where(on, 0.0, r - left)
    switch = np.where(on, near, np.floor(r) + 1).astype(np.int64)  # first step starting at or after t_k
    nstep = int(left[-1] + (frac[-1] > 0))
    held = np.searchsorted(switch, np.arange(nstep), side="right") - 1
    return Schedule(float(dt), nstep, held, left, frac)


def hold_on_steps(u: np.ndarray, sched: Schedule) -> np.ndarray:
    """Per-sample inputs (N, ...) as the (nstep, ...) per-step inputs of :func:`schedule`'s hold."""
    return np.asarray(u)[sched.held]


def read_at_samples(q: np.ndarray, v: np.ndarray, sched: Schedule) -> np.ndarray:
    """An angle at the sample times from its simulated angle ``q`` and velocity ``v`` (nstep + 1,)
    at the physics steps: cubic Hermite interpolation between the two bracketing steps.

    Why it is 4th-order accurate, matching RK4: the cubic Hermite interpolant of a smooth q from q
    and its derivative at both ends of a step of length dt errs by (s (1 - s))^2 dt^4 / 4! times
    the 4th derivative of q somewhere in the step, at most dt^4 / 384 of its maximum (s the
    fraction of the step). The end values are the integrator's states: RK4's global error is
    O(dt^4) in the angle and in the velocity, and they enter the interpolant with weights of at
    most 1 (on the angles) and 4 dt / 27 (on the velocities), so they add O(dt^4) as well. Linear
    interpolation of the angle alone would be O(dt^2) and lose RK4's accuracy between steps;
    Hermite needs nothing beyond the states each step already gives. (With a first-order
    integrator the states' own O(dt) error dominates instead.) Samples on a step boundary read the
    state exactly. Across a backlash impact q is not smooth and the bound holds on either side only.
    """
    i, s = sched.left, sched.frac
    j = np.minimum(i + 1, len(q) - 1)
    s2, s3 = s * s, s * s * s
    dt = sched.dt
    herm = (
        (2 * s3 - 3 * s2 + 1) * q[i]
        + (s3 - 2 * s2 + s) * dt * v[i]
        + (3 * s2 - 2 * s3) * q[j]
        + (s3 - s2) * dt * v[j]
    )
    return np.where(s == 0.0, q[i], herm)


def sample_outputs(
    model: mujoco.MjModel, exp: Experiment, adr: Addresses, sched: Schedule, traj: np.ndarray
) -> np.ndarray:
    """y_hat (N, ny) of an irregular run from its full-physics states ``traj`` (nstep + 1, nstate)
    at the physics steps (the initial state first): held outputs read their held angle."""
    y = np.empty((len(exp.t), len(exp.outputs)))
    free = exp.free_outputs
    for col, name in enumerate(exp.outputs):
        if name in exp.fixed:
            y[:, col] = exp.fixed[name]
            continue
        k = free.index(name)
        q = traj[:, 1 + np.array(adr.qpos[k])].sum(axis=1)
        v = traj[:, 1 + model.nq + np.array(adr.vel[k])].sum(axis=1)
        y[:, col] = apply_measurement_effects(model, name, read_at_samples(q, v, sched))
    return y


def step_controls(
    model: mujoco.MjModel, exp: Experiment, adr: Addresses, sched: Schedule, nstep: int
) -> np.ndarray:
    """Per-step commands (nstep, nu) of an irregular run as the motor sees them (input effects),
    held by :func:`hold_on_steps` and padded with the last held command up to ``nstep``."""
    ctrl = np.zeros((nstep, model.nu))
    for j, (name, aid) in enumerate(zip(exp.inputs, adr.act, strict=True)):
        if aid < 0:
            continue
        u = hold_on_steps(apply_input_effects(model, name, exp.u[:, j]), sched)
        ctrl[: len(u), aid] = u
        ctrl[len(u) :, aid] = u[-1]
    return ctrl


def _initial_state(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    exp: Experiment,
    adr: Addresses,
    init: Mapping[str, tuple[float, float]] | None,
) -> np.ndarray:
    """Full-physics state at rest at the first reading (less the sensor offset), or ``init``; the
    actuators as the run's history leaves them (:func:`prime_actuators`)."""
    mujoco.mj_resetData(model, data)
    for k, name in enumerate(exp.free_outputs):
        col = exp.outputs.index(name)
        offset = _numeric(model, f"effect_offset_{name}")
        reading = float(exp.y[0, col]) - (float(offset[0]) if offset is not None else 0.0)
        set_output_state(model, data, adr, k, (init or {}).get(name, (reading, 0.0)))
    prime_actuators(model, data, exp, adr.act)
    state = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    return state


def predict(
    model: mujoco.MjModel,
    experiments: Sequence[Experiment],
    *,
    initial: Sequence[Mapping[str, tuple[float, float]] | None] | None = None,
    nthread: int | None = None,
) -> list[np.ndarray]:
    """Simulate experiments (all compiled into the same ``model``) and return predicted y per run.

    Each run starts at rest from its first measured angles (less the model's sensor offset, if
    any) unless ``initial[i]`` maps a joint to
    (angle rad, velocity rad/s). Commands are zero-order held for one sample period and pass
    through the input effects; readings pass through the measurement effects. Returns arrays of
    shape (N_i, len(outputs)); held outputs read their held angle. Runs of different length are
    batched in one ``mujoco.rollout`` call, padded with their last command. Regular runs whose
    period is a whole number of timesteps (:func:`on_step_grid`) share one sample period; the
    others (irregular time, or a period that is no multiple of the timestep) are simulated at their
    sample times (:func:`schedule`, :func:`read_at_samples`) in a second batched call.
    """
    if not experiments:
        return []
    initial = list(initial) if initial is not None else [None] * len(experiments)
    out: list[np.ndarray | None] = [None] * len(experiments)
    for fast, simulate in ((True, _predict_regular), (False, _predict_irregular)):
        idx = [i for i, e in enumerate(experiments) if on_step_grid(e, model.opt.timestep) == fast]
        if idx:
            preds = simulate(model, [experiments[i] for i in idx], [initial[i] for i in idx], nthread)
            for i, y in zip(idx, preds, strict=True):
                out[i] = y
    return out  # type: ignore[return-value]


def _predict_regular(
    model: mujoco.MjModel,
    experiments: Sequence[Experiment],
    initial: Sequence[Mapping[str, tuple[float, float]] | None],
    nthread: int | None,
) -> list[np.ndarray]:
    data = mujoco.MjData(model)
    nsub_f = experiments[0].h / model.opt.timestep
    nsub = round(nsub_f)
    if abs(nsub_f - nsub) > 1e-6 or nsub < 1:
        raise ModelError(
            f"timestep {model.opt.timestep} s does not divide the sample period {experiments[0].h} s"
        )
    nmax = max(len(e.t) for e in experiments)
    states0, controls, addrs = [], [], []
    for exp, init in zip(experiments, initial, strict=True):
        adr = addresses(model, exp)
        addrs.append(adr)
        states0.append(_initial_state(model, data, exp, adr, init))
        ctrl = np.zeros((nmax - 1, model.nu))
        for j, (name, aid) in enumerate(zip(exp.inputs, adr.act, strict=True)):
            if aid < 0:
                continue
            u = apply_input_effects(model, name, exp.u[:, j])
            padded = np.concatenate([u[:-1], np.full(nmax - len(u), u[-1])]) if nmax > len(u) else u[:-1]
            ctrl[:, aid] = padded
        controls.append(np.repeat(ctrl, nsub, axis=0))
    if nmax > 1:
        datas = [mujoco.MjData(model) for _ in range(max(1, nthread or 1))]
        states, _ = rollout.rollout(model, datas, np.array(states0), np.array(controls))
    out = []
    for i, (exp, adr) in enumerate(zip(experiments, addrs, strict=True)):
        n = len(exp.t)
        traj = (
            np.vstack([states0[i][None], states[i, nsub - 1 :: nsub][: n - 1]]) if n > 1 else states0[i][None]
        )
        out.append(readings_along(model, exp, adr.qpos, traj))
    return out


def readings_along(model: mujoco.MjModel, exp: Experiment, qpos: Sequence[Sequence[int]],
                   traj: np.ndarray) -> np.ndarray:  # fmt: skip
    """``exp``'s outputs (len(traj), len(outputs)) along ``traj`` (full physics states, one per
    sample): a free output reads the sum of its hinge's and its backlash's angle (``qpos``
    addresses per free output) through the measurement effects, a held one its held angle."""
    y = np.empty((len(traj), len(exp.outputs)))
    free = exp.free_outputs
    for col, name in enumerate(exp.outputs):
        if name in exp.fixed:
            y[:, col] = exp.fixed[name]
            continue
        angle = traj[:, 1 + np.array(qpos[free.index(name)])].sum(axis=1)
        y[:, col] = apply_measurement_effects(model, name, angle)
    return y


def _predict_irregular(
    model: mujoco.MjModel,
    experiments: Sequence[Experiment],
    initial: Sequence[Mapping[str, tuple[float, float]] | None],
    nthread: int | None,
) -> list[np.ndarray]:
    data = mujoco.MjData(model)
    scheds = [schedule(e.t, model.opt.timestep) for e in experiments]
    nmax = max(s.nstep for s in scheds)
    addrs = [addresses(model, e) for e in experiments]
    states0 = np.array(
        [_initial_state(model, data, e, a, i) for e, a, i in zip(experiments, addrs, initial, strict=True)]
    )
    datas = [mujoco.MjData(model) for _ in range(max(1, nthread or 1))]
    if model.nu:
        controls = np.array(
            [step_controls(model, e, a, s, nmax) for e, a, s in zip(experiments, addrs, scheds, strict=True)]
        )
        states, _ = rollout.rollout(model, datas, states0, controls)
    else:
        states, _ = rollout.rollout(model, datas, states0, nstep=nmax)
    return [
        sample_outputs(model, e, a, s, np.vstack([states0[i][None], states[i, : s.nstep]]))
        for i, (e, a, s) in enumerate(zip(experiments, addrs, scheds, strict=True))
    ]


def residuals(experiments: Sequence[Experiment], predictions: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Measured minus predicted angles per run, shape (N_i, ny) each."""
    return [e.y - p for e, p in zip(experiments, predictions, strict=True)]


def timing_notes(experiments: Sequence[Experiment]) -> list[str]:
    """One line each for the runs resampled onto a regular grid, the runs simulated at their
    irregular recorded times and the runs split at time gaps (none for regular, whole runs)."""
    resampled = [f"{e.name} (median step {1e3 * e.resampled_from:.3g} ms -> h = {1e3 * e.h:.3g} ms)"
                 for e in experiments if e.resampled_from is not None]  # fmt: skip
    irregular = [e.name for e in experiments if not e.regular]
    pieces: dict[str, int] = {}
    for e in experiments:
        if e.segment is not None:
            pieces[e.name.rsplit(".part", 1)[0]] = e.segment[1]
    lines = []
    if resampled:
        lines.append("resampled onto a regular grid (angles by cubic spline, inputs held): " + ", ".join(resampled))
    if irregular:
        lines.append("simulated at the recorded irregular times (inputs held): " + ", ".join(irregular))
    if pieces:
        lines.append("split at time gaps into pieces: " + ", ".join(f"{n} x{k}" for n, k in pieces.items()))
    return lines
