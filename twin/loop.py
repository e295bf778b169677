"""The 5 ms control loop: physics at the model timestep, a sampled controller with ZOH and saturation.

Per tick k (t_k = k h, h = 5 ms):

1. the true state x_k is read (logged, never shown to the controller);
2. the sensors sample the angles: ``ideal`` = the angles themselves, ``realistic`` = the MJCF
   sensor chain (wrap, dead zone, noise, ADC) then calibration and unwrapping (:mod:`twin.sensors`);
3. ``u_k = controller.step(t_k, y_k)``, saturated to |u| <= 1 and held for h (ZOH);
4. disturbances act on the plant: an :class:`InputStep` adds to the motor input (the sum is
   saturated by the actuator's ctrlrange), a :class:`TorqueImpulse` applies a generalized force on
   a joint's dof (``qfrc_applied``) for its width;
5. the physics steps h / timestep times (RK4 at 2.5 ms: two steps).

A controller that raises or returns a non-finite command stops the run with ControllerError, and a
simulation that diverges (MuJoCo resets the state after a non-finite or huge position, velocity or
acceleration) with SimulationError; the ticks before either are in ``err.result`` and in the log,
which is closed cleanly.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from twin.controllers import Controller
from twin.effects import command_effects, has_io_effects, reading_effects
from twin.errors import ControllerError, OptionError, ParameterError, SimulationError, show
from twin.model import BACKLASH_SUFFIX, Twin
from twin.sensors import TWO_PI, SensorChain, Unwrapper, calibrate_chain, sensor_chain_from_model
from twin.signals import SAMPLE_PERIOD
from twin.simulate import diverged, divergence_error, substeps

SENSOR_MODES = ("ideal", "realistic")


@dataclass(frozen=True)
class TorqueImpulse:
    """An impulse ``impulse`` (N m s) on ``joint``'s dof from ``t0`` (s), spread over ``width`` (s).

    ``joint`` "" is the rig's last joint (theta2 on the shipped model), resolved by :func:`run_loop`."""

    t0: float
    impulse: float
    joint: str = ""
    width: float = SAMPLE_PERIOD

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t0) and self.t0 >= 0 and math.isfinite(self.impulse)):
            raise ParameterError(f"torque impulse t0={show(self.t0)}, impulse={show(self.impulse)}: need finite, t0 >= 0")
        if not self.width > 0:
            raise ParameterError(f"torque impulse width = {show(self.width)}: must be > 0 s")

    def torque(self, t: float) -> float:
        return self.impulse / self.width if self.t0 - 1e-12 <= t < self.t0 + self.width - 1e-12 else 0.0

    def describe(self) -> str:
        return f"impulse:{self.t0}:{self.impulse}:{self.joint}"

    def on(self, twin: Twin) -> TorqueImpulse:
        """This impulse with its joint resolved on ``twin``'s rig; ParameterError for a joint it lacks."""
        joints = twin.rig.joint_names
        if not self.joint:
            return TorqueImpulse(self.t0, self.impulse, joints[-1], self.width)
        if self.joint not in joints:
            raise ParameterError(f"torque impulse joint {self.joint!r}: expected one of {', '.join(joints)}")
        return self


@dataclass(frozen=True)
class InputStep:
    """A step of ``amplitude`` (normalized command) added to the motor input from ``t0`` (s)."""

    t0: float
    amplitude: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t0) and self.t0 >= 0 and math.isfinite(self.amplitude)):
            raise ParameterError(f"input step t0={show(self.t0)}, amplitude={show(self.amplitude)}: need finite, t0 >= 0")

    def offset(self, t: float) -> float:
        return self.amplitude if t >= self.t0 - 1e-12 else 0.0

    def describe(self) -> str:
        return f"step:{self.t0}:{self.amplitude}"


Disturbance = TorqueImpulse | InputStep


def parse_disturbance(text: str) -> Disturbance:
    """``impulse:T0:J[:JOINT]`` (N m s, on the rig's last joint by default) or ``step:T0:A`` -> a disturbance."""
    parts = text.split(":")
    try:
        if parts[0] == "impulse" and len(parts) in (3, 4):
            return TorqueImpulse(float(parts[1]), float(parts[2]), *(parts[3:4] or [""]))
        if parts[0] == "step" and len(parts) == 3:
            return InputStep(float(parts[1]), float(parts[2]))
    except ValueError as err:
        if re.search(r"could not convert", str(err)):
            raise OptionError(f"disturbance {text!r}: numbers expected, e.g. impulse:1.0:0.002 or step:1.0:0.1") from None
        raise OptionError(f"disturbance {text!r}: {err}") from None
    raise OptionError(f"disturbance {text!r}: expected impulse:T0:J[:JOINT] or step:T0:A")


@dataclass(frozen=True)
class LoopResult:
    """A closed-loop run, N ticks at period h.

    t (N,) s; x (N, 5) true state at each tick (dtheta1, dtheta2, theta1, theta2, T);
    y (N, 2) angles the controller saw (rad); v (N, 2) sensor voltages (V; NaN for ideal sensors);
    u (N,) saturated controller command held on [t_k, t_k + h); u_applied (N,) motor input after
    the input disturbance; tau (N,) disturbance torque on the impulse dof (N m);
    estimate (N, 5) observer estimate or None; internals: name -> (N,) controller signals.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    v: np.ndarray
    u: np.ndarray
    u_applied: np.ndarray
    tau: np.ndarray
    estimate: np.ndarray | None
    internals: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.t)
        shapes = {"x": (n, 5), "y": (n, 2), "v": (n, 2), "u": (n,), "u_applied": (n,), "tau": (n,)}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"LoopResult.{name} has shape {getattr(self, name).shape}, expected {shape}")

    @property
    def theta(self) -> np.ndarray:
        """True angles (N, 2), rad."""
        return self.x[:, 2:4]


class _Sensors:
    """Ideal (identity) or realistic (chain + calibration + unwrapping) angle sensors, scalar code.

    ``read`` does per joint what :func:`twin.sensors.voltage` and :class:`twin.sensors.Unwrapper`
    do, on two floats instead of one-element arrays (the array path costs ~20 us a tick).
    """

    def __init__(self, twin: Twin, mode: str, rng: np.random.Generator, initial: np.ndarray) -> None:
        if mode not in SENSOR_MODES:
            raise OptionError(f"sensor mode {mode!r}: expected one of {', '.join(SENSOR_MODES)}")
        self.mode = mode
        self.rng = rng
        self.joints = twin.joints
        self.chains: list[SensorChain] = []
        self.unwrappers: list[Unwrapper] = []
        if mode == "realistic":
            for joint, start in zip(twin.joints, initial, strict=True):
                chain = sensor_chain_from_model(twin.model, joint)
                gamma0, gamma1 = calibrate_chain(chain, rng=rng)
                self.chains.append(chain)
                self.unwrappers.append(Unwrapper(gamma0, gamma1, vmax=chain.vmax, initial=float(start)))

    def voltage(self, i: int, theta: float) -> float:
        """The raw reading of sensor i for angle theta (rad), as :func:`twin.sensors.voltage`."""
        c = self.chains[i]
        phi = theta % TWO_PI
        if c.deadzone is not None and c.deadzone[0] <= phi < c.deadzone[1]:
            phi = c.deadzone[0]
        v = (c.gamma0 + c.gamma1 * phi) % c.vmax
        if c.noise > 0:
            v += float(self.rng.normal(0.0, c.noise))
        v = min(c.vmax, max(0.0, v))
        if c.lsb is not None:
            v = min(2**c.bits - 1, max(0.0, round(v / c.lsb))) * c.lsb  # type: ignore[operator]
        return v

    def read(self, theta1: float, theta2: float) -> tuple[float, float, float, float]:
        """(y1, y2, v1, v2): calibrated angles (rad) and voltages (V; NaN for ideal sensors)."""
        if self.mode == "ideal":
            return theta1, theta2, math.nan, math.nan
        v1, v2 = self.voltage(0, theta1), self.voltage(1, theta2)
        return self.unwrappers[0].update(v1), self.unwrappers[1].update(v2), v1, v2

    def settings(self) -> dict[str, object]:
        out: dict[str, object] = {"mode": self.mode}
        for joint, chain, w in zip(self.joints, self.chains, self.unwrappers, strict=False):
            out[joint] = {
                "gamma0": chain.gamma0, "gamma1": chain.gamma1, "vmax": chain.vmax,
                "deadzone": list(chain.deadzone) if chain.deadzone else None,
                "noise": chain.noise, "bits": chain.bits,
                "calibrated_gamma0": w.gamma0, "calibrated_gamma1": w.gamma1,
            }
        return out


def _plain(twin: Twin) -> bool:
    """True when x can be read straight from qpos/qvel/act after mj_step (no held or backlash joints,
    a first-order motor whose torque is km * act)."""
    model = twin.model
    if twin.fixed or not twin.has_motor or any(twin.has_joint(j + BACKLASH_SUFFIX) for j in twin.joints):
        return False
    a = twin.actuator_id
    return bool(
        int(model.actuator_actnum[a]) == 1
        and int(model.actuator_dyntype[a]) in (int(mujoco.mjtDyn.mjDYN_FILTER), int(mujoco.mjtDyn.mjDYN_FILTEREXACT))
        and int(model.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE)
        and int(model.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED)
        and not model.actuator_forcelimited[a]
        and not model.actuator_actearly[a]
    )


def _state_reader(twin: Twin, data: mujoco.MjData) -> Callable[[], tuple[float, ...]]:
    """x (5 floats) of ``data`` *after* mj_step, with addresses resolved once.

    After mj_step, ``actuator_force`` still holds the force at the start of the step, so T is taken
    from the motor's filter state (T = km * act) for the plain first-order motor; any other model
    (held joints, backlash, other actuators) pays one mj_forward and uses ``twin.state``.
    """
    model = twin.model
    if not _plain(twin):
        def slow() -> tuple[float, ...]:
            mujoco.mj_forward(model, data)
            return tuple(twin.state(data).tolist())

        return slow
    qpos, qvel, act = data.qpos, data.qvel, data.act
    p1, p2 = (twin.qpos_adr(j) for j in twin.joints)
    d1, d2 = (twin.dof_adr(j) for j in twin.joints)
    a = int(model.actuator_actadr[twin.actuator_id])
    gain = twin.gain

    def read() -> tuple[float, ...]:
        return qvel.item(d1), qvel.item(d2), qpos.item(p1), qpos.item(p2), gain * act.item(a)

    return read


def _schedules(
    disturbances: Sequence[Disturbance], times: list[float], twin: Twin
) -> tuple[list[float], list[float], list[tuple[tuple[int, float], ...] | None]]:
    """Per tick: input offset, total disturbance torque and the (dof, torque) pairs to apply (None: none).

    Only the ticks where a disturbance acts are visited (a step from its start on, an impulse for
    its width), with the same per-tick values as ``InputStep.offset`` / ``TorqueImpulse.torque``.
    """
    n = len(times)
    offsets, taus = [0.0] * n, [0.0] * n
    forces: list[tuple[tuple[int, float], ...] | None] = [None] * n
    steps = [d for d in disturbances if isinstance(d, InputStep)]
    impulses = [d for d in disturbances if isinstance(d, TorqueImpulse)]
    t = np.asarray(times)
    for s in steps:
        for k in range(int(np.searchsorted(t, s.t0 - 1e-12)), n):
            offsets[k] += s.offset(times[k])
    if impulses:
        dofs = sorted({twin.dof_adr(d.joint) for d in impulses})
        active: set[int] = set()
        for d in impulses:
            lo, hi = np.searchsorted(t, [d.t0 - 1e-12 - 1e-9, d.t0 + d.width + 1e-9])
            active.update(range(int(lo), int(hi)))
        for k in sorted(active):
            tau = 0.0
            per_dof = dict.fromkeys(dofs, 0.0)
            for d in impulses:
                torque = d.torque(times[k])
                per_dof[twin.dof_adr(d.joint)] += torque
                tau += torque
            taus[k] = tau
            forces[k] = tuple(per_dof.items()) if any(per_dof.values()) else None
    return offsets, taus, forces


def run_loop(
    twin: Twin,
    controller: Controller,
    *,
    x0: np.ndarray,
    duration: float,
    sensor: str = "ideal",
    disturbances: Sequence[Disturbance] = (),
    logger: object | None = None,
    seed: int = 0,
    h: float = SAMPLE_PERIOD,
    sensor_initial: np.ndarray | None = None,
    check_divergence: bool = True,
) -> LoopResult:
    """Run ``controller`` against the twin from x0 (5,) for ``duration`` s; N = round(duration/h) + 1 ticks.

    ``sensor`` is "ideal" or "realistic"; ``seed`` seeds the sensor noise (the only randomness, so a
    run is reproducible). ``sensor_initial`` (2,) rad is the pose the unwrapper assumes at start
    (default: the true start angles, i.e. the rig is switched on at a known pose). ``logger`` is a
    :class:`twin.logging.LoopLogger` (or anything with its ``start``, ``batch``, ``write`` and
    ``close``) or None; every ``batch`` ticks it is handed the new ones.
    Raises ControllerError (with ``.result``, the ticks so far) if the controller fails, and
    SimulationError (with ``.result``) if the simulation diverges, unless ``check_divergence`` is
    False (a caller that scores trial models and treats a diverging one as a poor fit).
    """
    x0 = _checked_start(twin, x0, duration)
    disturbances = tuple(d.on(twin) if isinstance(d, TorqueImpulse) else d for d in disturbances)
    data = mujoco.MjData(twin.model)
    twin.set_state(data, x0)
    start_angles = np.asarray(sensor_initial if sensor_initial is not None else x0[2:4], dtype=float)
    sensors = _Sensors(twin, sensor, np.random.default_rng(seed), start_angles)
    controller.reset()
    times = (np.arange(round(duration / h) + 1) * h).tolist()
    ticks = _Ticks(times, *_schedules(disturbances, times, twin))
    if logger is not None:
        logger.start(  # type: ignore[attr-defined]
            twin=twin, controller=controller, initial_state=twin.initial_state_vector(data),
            run={"x0": x0.tolist(), "duration": duration, "h": h, "sensor": sensors.settings(), "seed": seed,
                 "disturbances": [d.describe() for d in disturbances], "sensor_initial": start_angles.tolist()},
        )  # fmt: skip
    command_fx, reading_fx = has_io_effects(twin.model, actuator=twin.motor or "", joints=twin.joints)
    read_sensors = _with_reading_effects(twin, sensors.read) if reading_fx else sensors.read
    error: ControllerError | SimulationError | None = None
    try:
        error = _ticks_run(twin, controller, data, read_sensors, ticks, logger=logger, h=h, command_fx=command_fx,
                           check_divergence=check_divergence)  # fmt: skip
    finally:
        if logger is not None:
            ticks.write(logger, len(ticks.xs))
            status = "ok" if error is None and len(ticks.xs) == len(times) else f"stopped: {error}"
            logger.close(status=status)  # type: ignore[attr-defined]
    result = _result(np.asarray(times), ticks.xs, ticks.ys, ticks.us, ticks.taus,
                     ticks.est if hasattr(controller, "estimate") else None, ticks.inner)  # fmt: skip
    if error is not None:
        error.result = result  # type: ignore[attr-defined]
        raise error
    return result


def _checked_start(twin: Twin, x0: np.ndarray, duration: float) -> np.ndarray:
    """``x0`` as 5 floats, after the checks of a run's duration, rig and initial state."""
    if not (math.isfinite(duration) and duration > 0):
        raise ParameterError(f"duration = {show(duration)}: must be > 0 s")
    x0 = np.asarray(x0, dtype=float)
    if len(twin.joints) != 2:
        raise ParameterError(f"model {twin.source}: the control loop runs a rig of two hinges, this one has "
                             f"{len(twin.joints)} ({', '.join(twin.joints)})")
    if x0.shape != (5,) or not np.all(np.isfinite(x0)):
        raise ParameterError(f"initial state must be 5 finite numbers, got {show(x0)}")
    return x0


def _with_reading_effects(twin: Twin, raw_read: Callable[[float, float], tuple[float, float, float, float]],
                          ) -> Callable[[float, float], tuple[float, float, float, float]]:  # fmt: skip
    """(q1, q2) -> (y1, y2, v1, v2): ``raw_read``, then the model's reading effects (a sensor
    offset or dead zone in the MJCF) on the angles."""
    model, joints = twin.model, twin.joints

    def read(q1: float, q2: float) -> tuple[float, float, float, float]:
        y1, y2, v1, v2 = raw_read(q1, q2)
        return float(reading_effects(model, joints[0], y1)), float(reading_effects(model, joints[1], y2)), v1, v2

    return read


@dataclass
class _Ticks:
    """The run's per-tick schedules (times s, input offsets, disturbance torques N m, applied
    forces) and what the ticks so far recorded: true state, readings, commands, estimates and
    controller internals. The logger is handed them every ``batch`` ticks: nothing per tick."""

    times: list[float]
    offsets: list[float]
    taus: list[float]
    forces: list[tuple[tuple[int, float], ...] | None]
    xs: list[tuple[float, ...]] = field(default_factory=list)
    ys: list[tuple[float, float, float, float]] = field(default_factory=list)
    us: list[tuple[float, float]] = field(default_factory=list)
    est: list[list[float] | None] = field(default_factory=list)
    inner: list[dict[str, float]] = field(default_factory=list)
    written: int = 0

    def write(self, logger: object, stop: int) -> None:
        logger.write(t=self.times, x=self.xs, y=self.ys, u=self.us, tau=self.taus, estimate=self.est,  # type: ignore[attr-defined]
                     internals=self.inner, start=self.written, stop=stop)  # fmt: skip
        self.written = stop


def _command(controller: Controller, tk: float, y1: float, y2: float) -> float:
    """The controller's command at ``tk``; ControllerError if it raises or is not finite."""
    try:
        command = float(controller.step(tk, np.array((y1, y2))))
    except Exception as err:  # a user plug-in may raise anything: stop the run, keep the log
        raise ControllerError(f"controller {controller.name!r} raised at t = {tk:.3f} s: "
                              f"{type(err).__name__}: {err}") from err  # fmt: skip
    if not math.isfinite(command):
        raise ControllerError(f"controller {controller.name!r} returned u = {command} at t = {tk:.3f} s")
    return command


def _ticks_run(twin: Twin, controller: Controller, data: mujoco.MjData,
               read_sensors: Callable[[float, float], tuple[float, float, float, float]], ticks: _Ticks, *,
               logger: object | None, h: float, command_fx: bool, check_divergence: bool,
               ) -> ControllerError | SimulationError | None:  # fmt: skip
    """Every tick of the run (module doc), recorded in ``ticks`` and handed to ``logger`` in
    batches; the error that stopped it, or None (a divergence before a controller's error wins).
    ``command_fx``: whether the model has input effects on the motor command. The loop binds what
    it calls per tick to locals."""
    model, times, offsets, forces = twin.model, ticks.times, ticks.offsets, ticks.forces
    motor = twin.motor or ""
    n_sub, aid, read_state = substeps(twin, h), twin.actuator_id, _state_reader(twin, data)
    has_estimate, internals_of = hasattr(controller, "estimate"), controller.internals
    ctrl, qfrc, mj_step = data.ctrl, data.qfrc_applied, mujoco.mj_step
    xs, ys, us, est, inner = ticks.xs, ticks.ys, ticks.us, ticks.est, ticks.inner
    batch = int(logger.batch) if logger is not None else len(times) + 1  # type: ignore[attr-defined]
    forced, last = False, len(times) - 1
    # after tick k's steps data.time is t_k + h; MuJoCo's reset after a divergence sets it back to 0,
    # so it then lags by at least one timestep (a reset in the very first step is caught at the end)
    lag = h - 0.5 * model.opt.timestep if check_divergence else -math.inf
    error: ControllerError | None = None
    for k, tk in enumerate(times):
        x = read_state()
        y1, y2, v1, v2 = read_sensors(x[2], x[3])
        try:
            command = _command(controller, tk, y1, y2)
        except ControllerError as err:
            error = err
            break
        u = 1.0 if command > 1.0 else (-1.0 if command < -1.0 else command)
        applied = u + offsets[k]
        force = forces[k]
        if force is not None:
            for dof, torque in force:
                qfrc[dof] = torque
            forced = True
        elif forced:
            qfrc[:] = 0.0
            forced = False
        ctrl[aid] = float(command_effects(model, motor, applied)) if command_fx else applied
        values = dict(internals_of())  # a copy: a plug-in may hand out one dict it keeps changing
        e = controller.estimate if has_estimate else None  # type: ignore[attr-defined]
        xs.append(x)
        ys.append((y1, y2, v1, v2))
        us.append((u, applied))
        est.append(e.tolist() if e is not None else None)
        inner.append(values)
        if k + 1 - ticks.written == batch:
            ticks.write(logger, k + 1)
        if k < last:
            mj_step(model, data, n_sub)
            if data.time < tk + lag:
                return divergence_error(twin, tk + h - data.time)  # the start of the step that was reset
    if check_divergence and diverged(data):  # a controller that failed on a diverged state: the divergence
        return divergence_error(twin, _first_nonfinite(times, xs))
    return error


def _first_nonfinite(times: Sequence[float], xs: Sequence[tuple[float, ...]]) -> float:
    """Time of the first tick whose state is not finite (a divergence MuJoCo did not reset), else 0."""
    finite = np.all(np.isfinite(np.array(xs, dtype=float).reshape(len(xs), -1)), axis=1)
    return float(times[int(np.argmin(finite))]) if not np.all(finite) else 0.0


def _result(
    t: np.ndarray, xs: list[tuple[float, ...]], ys: list[tuple[float, float, float, float]],
    us: list[tuple[float, float]], taus: list[float], est: list[list[float] | None] | None,
    inner: list[dict[str, float]],
) -> LoopResult:
    done = len(xs)
    yv = np.array(ys, dtype=float).reshape(done, 4)
    uu = np.array(us, dtype=float).reshape(done, 2)
    keys = tuple(inner[0]) if inner else ()
    if all(tuple(v) == keys for v in inner):  # the usual case: the same internals every tick
        table = np.array([tuple(v.values()) for v in inner], dtype=float).reshape(done, len(keys))
        internals = {name: table[:, i].copy() for i, name in enumerate(keys)}
    else:
        names: dict[str, None] = {}
        for values in inner:
            names.update(dict.fromkeys(values))
        internals = {name: np.array([float(v.get(name, math.nan)) for v in inner]) for name in names}
    estimate = None
    if est is not None:
        estimate = np.full((done, 5), np.nan)
        for k, e in enumerate(est):
            if e is not None:
                estimate[k] = e
    return LoopResult(
        t=t[:done], x=np.array(xs, dtype=float).reshape(done, 5), y=yv[:, :2].copy(), v=yv[:, 2:].copy(),
        u=uu[:, 0].copy(), u_applied=uu[:, 1].copy(), tau=np.array(taus[:done], dtype=float),
        estimate=estimate, internals=internals,
    )
