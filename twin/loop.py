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

A controller that raises or returns a non-finite command stops the run with ControllerError; the
ticks before it are in ``err.result`` and in the log, which is closed cleanly.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from twin.controllers import Controller
from twin.errors import ControllerError
from twin.model import BACKLASH_SUFFIX, JOINTS, Twin
from twin.sensors import SensorChain, Unwrapper, calibrate_chain, sensor_chain_from_model, voltage
from twin.signals import SAMPLE_PERIOD
from twin.simulate import substeps

SENSOR_MODES = ("ideal", "realistic")


@dataclass(frozen=True)
class TorqueImpulse:
    """An impulse ``impulse`` (N m s) on ``joint``'s dof from ``t0`` (s), spread over ``width`` (s)."""

    t0: float
    impulse: float
    joint: str = "theta2"
    width: float = SAMPLE_PERIOD

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t0) and self.t0 >= 0 and math.isfinite(self.impulse)):
            raise ValueError(f"torque impulse t0={self.t0!r}, impulse={self.impulse!r}: need finite, t0 >= 0")
        if not self.width > 0:
            raise ValueError(f"torque impulse width = {self.width!r}: must be > 0 s")
        if self.joint not in JOINTS:
            raise ValueError(f"torque impulse joint {self.joint!r}: expected one of {', '.join(JOINTS)}")

    def torque(self, t: float) -> float:
        return self.impulse / self.width if self.t0 - 1e-12 <= t < self.t0 + self.width - 1e-12 else 0.0

    def describe(self) -> str:
        return f"impulse:{self.t0}:{self.impulse}:{self.joint}"


@dataclass(frozen=True)
class InputStep:
    """A step of ``amplitude`` (normalized command) added to the motor input from ``t0`` (s)."""

    t0: float
    amplitude: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t0) and self.t0 >= 0 and math.isfinite(self.amplitude)):
            raise ValueError(f"input step t0={self.t0!r}, amplitude={self.amplitude!r}: need finite, t0 >= 0")

    def offset(self, t: float) -> float:
        return self.amplitude if t >= self.t0 - 1e-12 else 0.0

    def describe(self) -> str:
        return f"step:{self.t0}:{self.amplitude}"


Disturbance = TorqueImpulse | InputStep


def parse_disturbance(text: str) -> Disturbance:
    """``impulse:T0:J[:JOINT]`` (N m s on theta2 by default) or ``step:T0:A`` -> a disturbance."""
    parts = text.split(":")
    try:
        if parts[0] == "impulse" and len(parts) in (3, 4):
            return TorqueImpulse(float(parts[1]), float(parts[2]), *(parts[3:4] or ["theta2"]))
        if parts[0] == "step" and len(parts) == 3:
            return InputStep(float(parts[1]), float(parts[2]))
    except ValueError as err:
        if re.search(r"could not convert", str(err)):
            raise ValueError(f"disturbance {text!r}: numbers expected, e.g. impulse:1.0:0.002 or step:1.0:0.1") from None
        raise ValueError(f"disturbance {text!r}: {err}") from None
    raise ValueError(f"disturbance {text!r}: expected impulse:T0:J[:JOINT] or step:T0:A")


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
    """Ideal (identity) or realistic (chain + calibration + unwrapping) angle sensors."""

    def __init__(self, twin: Twin, mode: str, rng: np.random.Generator, initial: np.ndarray) -> None:
        if mode not in SENSOR_MODES:
            raise ValueError(f"sensor mode {mode!r}: expected one of {', '.join(SENSOR_MODES)}")
        self.mode = mode
        self.rng = rng
        self.chains: list[SensorChain] = []
        self.unwrappers: list[Unwrapper] = []
        if mode == "realistic":
            for joint, start in zip(JOINTS, initial, strict=True):
                chain = sensor_chain_from_model(twin.model, joint)
                gamma0, gamma1 = calibrate_chain(chain, rng=rng)
                self.chains.append(chain)
                self.unwrappers.append(Unwrapper(gamma0, gamma1, vmax=chain.vmax, initial=float(start)))

    def read(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.mode == "ideal":
            return theta.copy(), np.full(2, np.nan)
        v = np.array([voltage(c, np.array([q]), rng=self.rng)[0] for c, q in zip(self.chains, theta, strict=True)])
        y = np.array([w.update(vi) for w, vi in zip(self.unwrappers, v, strict=True)])
        return y, v

    def settings(self) -> dict[str, object]:
        out: dict[str, object] = {"mode": self.mode}
        for joint, chain, w in zip(JOINTS, self.chains, self.unwrappers, strict=False):
            out[joint] = {
                "gamma0": chain.gamma0, "gamma1": chain.gamma1, "vmax": chain.vmax,
                "deadzone": list(chain.deadzone) if chain.deadzone else None,
                "noise": chain.noise, "bits": chain.bits,
                "calibrated_gamma0": w.gamma0, "calibrated_gamma1": w.gamma1,
            }
        return out


def _state_reader(twin: Twin) -> object:
    """x of the state *after* mj_step, with addresses resolved once.

    After mj_step, ``actuator_force`` still holds the force at the start of the step, so T is taken
    from the motor's filter state (T = km * act) for the plain first-order motor; any other model
    (held joints, backlash, other actuators) pays one mj_forward and uses ``twin.state``.
    """
    model = twin.model
    plain = (
        not twin.fixed and twin.has_motor
        and not any(twin.has_joint(j + BACKLASH_SUFFIX) for j in JOINTS)
        and model.actuator_actnum[twin.actuator_id] == 1
        and model.actuator_biastype[twin.actuator_id] == mujoco.mjtBias.mjBIAS_NONE
        and model.actuator_gaintype[twin.actuator_id] == mujoco.mjtGain.mjGAIN_FIXED
    )
    if not plain:
        def slow(data: mujoco.MjData) -> np.ndarray:
            mujoco.mj_forward(model, data)
            return twin.state(data)

        return slow
    qpos = [twin.qpos_adr(j) for j in JOINTS]
    dof = [twin.dof_adr(j) for j in JOINTS]
    act = int(model.actuator_actadr[twin.actuator_id])
    gain = twin.gain

    def read(data: mujoco.MjData) -> np.ndarray:
        return np.array([data.qvel[dof[0]], data.qvel[dof[1]], data.qpos[qpos[0]], data.qpos[qpos[1]],
                         gain * data.act[act]])

    return read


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
) -> LoopResult:
    """Run ``controller`` against the twin from x0 (5,) for ``duration`` s; N = round(duration/h) + 1 ticks.

    ``sensor`` is "ideal" or "realistic"; ``seed`` seeds the sensor noise (the only randomness, so a
    run is reproducible). ``sensor_initial`` (2,) rad is the pose the unwrapper assumes at start
    (default: the true start angles, i.e. the rig is switched on at a known pose). ``logger`` is a
    :class:`twin.logging.LoopLogger` (or anything with its ``start``/``tick``/``close``) or None.
    Raises ControllerError (with ``.result``, the ticks so far) if the controller fails.
    """
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration = {duration!r}: must be > 0 s")
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (5,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"initial state must be 5 finite numbers, got {x0!r}")
    n_sub = substeps(twin, h)
    n_ticks = round(duration / h) + 1
    model = twin.model
    data = mujoco.MjData(model)
    twin.set_state(data, x0)
    rng = np.random.default_rng(seed)
    start_angles = np.asarray(sensor_initial if sensor_initial is not None else x0[2:4], dtype=float)
    sensors = _Sensors(twin, sensor, rng, start_angles)
    controller.reset()
    aid = twin.actuator_id
    impulses = [d for d in disturbances if isinstance(d, TorqueImpulse)]
    steps = [d for d in disturbances if isinstance(d, InputStep)]
    dofs = {d.joint: twin.dof_adr(d.joint) for d in impulses}
    has_estimate = hasattr(controller, "estimate")
    read_state = _state_reader(twin)

    t = np.arange(n_ticks) * h
    xs = np.empty((n_ticks, 5))
    ys = np.empty((n_ticks, 2))
    vs = np.empty((n_ticks, 2))
    us = np.empty(n_ticks)
    ua = np.empty(n_ticks)
    taus = np.empty(n_ticks)
    est = np.full((n_ticks, 5), np.nan) if has_estimate else None
    internals: dict[str, list[float]] = {}

    if logger is not None:
        logger.start(
            twin=twin,
            controller=controller,
            initial_state=twin.initial_state_vector(data),
            run={
                "x0": x0.tolist(), "duration": duration, "h": h, "sensor": sensors.settings(), "seed": seed,
                "disturbances": [d.describe() for d in disturbances],
                "sensor_initial": start_angles.tolist(),
            },
        )
    done = 0
    error: ControllerError | None = None
    try:
        for k in range(n_ticks):
            tk = float(t[k])
            x = read_state(data)
            y, v = sensors.read(x[2:4])
            try:
                command = float(controller.step(tk, y))
            except Exception as err:  # a user plug-in may raise anything: stop the run, keep the log
                error = ControllerError(f"controller {controller.name!r} raised at t = {tk:.3f} s: "
                                        f"{type(err).__name__}: {err}")
                break
            if not math.isfinite(command):
                error = ControllerError(f"controller {controller.name!r} returned u = {command} at t = {tk:.3f} s")
                break
            u = min(1.0, max(-1.0, command))
            applied = u + sum(s.offset(tk) for s in steps)
            tau = 0.0
            data.qfrc_applied[:] = 0.0
            for d in impulses:
                torque = d.torque(tk)
                data.qfrc_applied[dofs[d.joint]] += torque
                tau += torque
            data.ctrl[aid] = applied
            xs[k], ys[k], vs[k], us[k], ua[k], taus[k] = x, y, v, u, applied, tau
            inner = controller.internals()
            for key, value in inner.items():
                internals.setdefault(key, [math.nan] * k).append(float(value))
            if est is not None:
                e = controller.estimate  # type: ignore[attr-defined]
                if e is not None:
                    est[k] = e
            if logger is not None:
                logger.tick(k=k, t=tk, x=x, v=v, y=y, u=u, u_applied=applied, tau=tau,
                            estimate=est[k] if est is not None else None, internals=inner, data=data)
            done = k + 1
            if k + 1 < n_ticks:
                for _ in range(n_sub):
                    mujoco.mj_step(model, data)
    finally:
        if logger is not None:
            logger.close(status="ok" if error is None and done == n_ticks else f"stopped: {error}")
    result = LoopResult(
        t=t[:done], x=xs[:done], y=ys[:done], v=vs[:done], u=us[:done], u_applied=ua[:done], tau=taus[:done],
        estimate=est[:done] if est is not None else None,
        internals={key: np.asarray((vals + [math.nan] * done)[:done]) for key, vals in internals.items()},
    )
    if error is not None:
        error.result = result  # type: ignore[attr-defined]
        raise error
    return result
