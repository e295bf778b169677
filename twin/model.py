"""Loading the twin's MJCF and reading its state by name.

Everything that touches ``qpos``/``qvel``/``act`` goes through :class:`Twin`, which resolves joint and
actuator addresses by name once, so no caller slices raw arrays. Joints removed by
:func:`fix_joints` (a joint held during an experiment) read back as their held value.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from twin.errors import ModelError, ParameterError, one_line
from twin.profiler import disable_profiler
from twin.rig import BACKLASH_SUFFIX, Rig, hinge_names, rig_of

# Every simulation in the project loads its model through this module; the profiler's clock costs a
# third of each physics step and nothing here reads mjData.timer (twin/profiler.py).
disable_profiler()

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "model" / "rotpend.xml"

# the shipped model's names (another rig's come from its Rig, twin.rig)
JOINTS = ("theta1", "theta2")
ACTUATOR = "motor"
STATE_NAMES = ("dtheta1", "dtheta2", "theta1", "theta2", "T")
EQUILIBRIA: dict[str, tuple[float, float]] = {
    "up_up": (0.0, 0.0),
    "up_down": (0.0, -math.pi),
    "down_up": (-math.pi, -math.pi),
    "down_down": (-math.pi, 0.0),
}


def load_spec(path: str | Path | None = None) -> mujoco.MjSpec:
    """Parse, compile and check an MJCF file into an editable MjSpec (None: the shipped model).

    The loader of every command: a missing file, an MJCF that does not compile or one with a
    physically impossible value (:func:`check_physical`) raises a one-line ModelError or
    ParameterError naming the file.
    """
    path = Path(path) if path is not None else DEFAULT_MODEL
    if not path.is_file():
        raise ModelError(f"{path}: model file not found")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except (ValueError, RuntimeError) as err:
        raise ModelError(f"{path}: invalid MJCF: {_mujoco_message(err)}") from None
    return _checked(spec, path)


def spec_from_string(xml: str, *, source: object) -> mujoco.MjSpec:
    """:func:`load_spec` for MJCF text (a model stored in a log); ``source`` names it in errors."""
    try:
        spec = mujoco.MjSpec.from_string(xml)
    except (ValueError, RuntimeError) as err:
        raise ModelError(f"{source}: invalid MJCF: {_mujoco_message(err)}") from None
    return _checked(spec, source)


def _checked(spec: mujoco.MjSpec, source: object) -> mujoco.MjSpec:
    try:
        model = spec.compile()
    except (ValueError, RuntimeError) as err:
        raise ModelError(f"{source}: invalid MJCF: {_mujoco_message(err)}") from None
    check_physical(model, source=source)
    return spec


def _mujoco_message(err: BaseException) -> str:
    return one_line(err) or type(err).__name__


def compile_spec(spec: mujoco.MjSpec, *, source: object = "<spec>") -> mujoco.MjModel:
    """Compile a spec, turning MuJoCo's compile errors into ModelError."""
    try:
        return spec.compile()
    except (ValueError, RuntimeError) as err:
        raise ModelError(f"{source}: does not compile: {_mujoco_message(err)}") from None


def check_physical(model: mujoco.MjModel, *, source: object = "<model>") -> None:
    """Refuse values no physical rig has, naming the element and value; any rig's names.

    Impossible: a timestep <= 0; a negative mass or principal inertia; a negative viscous damping
    coefficient (linear, quadratic or cubic: each one alone would feed energy in at some speed),
    dry friction or armature on a joint, tendon or actuator; an actuator filter or muscle time
    constant <= 0. Raises ParameterError listing every problem on one line.
    """
    problems = list(_impossible_values(model))
    if problems:
        raise ParameterError(f"{source}: " + "; ".join(problems))


_DAMPING_TERMS = ("damping", "quadratic damping", "cubic damping")
_TIME_CONSTANTS = {
    int(mujoco.mjtDyn.mjDYN_FILTER): ("filter time constant",),
    int(mujoco.mjtDyn.mjDYN_FILTEREXACT): ("filter time constant",),
    int(mujoco.mjtDyn.mjDYN_MUSCLE): ("activation time constant", "deactivation time constant"),
}


def _element(model: mujoco.MjModel, kind: str, index: int) -> str:
    obj = {"body": mujoco.mjtObj.mjOBJ_BODY, "joint": mujoco.mjtObj.mjOBJ_JOINT,
           "tendon": mujoco.mjtObj.mjOBJ_TENDON, "actuator": mujoco.mjtObj.mjOBJ_ACTUATOR}[kind]  # fmt: skip
    name = mujoco.mj_id2name(model, obj, index)
    return f"{kind} {name!r}" if name else f"{kind} #{index}"


def _negative(where: str, what: str, values: np.ndarray, unit: str = "") -> list[str]:
    unit = f" {unit}" if unit else ""
    return [f"{where}: {what} = {float(v)!r}{unit}: must be >= 0" for v in np.atleast_1d(values) if not float(v) >= 0]


def _viscous(where: str, linear: float, poly: np.ndarray) -> list[str]:
    out: list[str] = []
    for term, value in zip(_DAMPING_TERMS, [linear, *np.atleast_1d(poly)], strict=False):
        out += _negative(where, term, np.array([value]))
    return out


def _impossible_values(model: mujoco.MjModel) -> list[str]:
    out: list[str] = []
    if not float(model.opt.timestep) > 0:
        out.append(f"option timestep = {float(model.opt.timestep)!r} s: must be > 0")
    for b in range(1, model.nbody):
        where = _element(model, "body", b)
        out += _negative(where, "mass", model.body_mass[b], "kg")
        out += _negative(where, "inertia", model.body_inertia[b], "kg m^2")
    for d in range(model.nv):
        where = _element(model, "joint", int(model.dof_jntid[d]))
        out += _viscous(where, model.dof_damping[d], model.dof_dampingpoly[d])
        out += _negative(where, "frictionloss", model.dof_frictionloss[d])
        out += _negative(where, "armature", model.dof_armature[d])
    for t in range(model.ntendon):
        where = _element(model, "tendon", t)
        out += _viscous(where, model.tendon_damping[t], model.tendon_dampingpoly[t])
        out += _negative(where, "frictionloss", model.tendon_frictionloss[t])
        out += _negative(where, "armature", model.tendon_armature[t])
    for a in range(model.nu):
        out += _actuator_problems(model, a)
    return out


def _actuator_problems(model: mujoco.MjModel, a: int) -> list[str]:
    where = _element(model, "actuator", a)
    out = _viscous(where, model.actuator_damping[a], model.actuator_dampingpoly[a])
    out += _negative(where, "armature", model.actuator_armature[a])
    for k, what in enumerate(_TIME_CONSTANTS.get(int(model.actuator_dyntype[a]), ())):
        tau = float(model.actuator_dynprm[a, k])
        if not tau > 0:
            out.append(f"{where}: {what} = {tau!r} s: must be > 0")
    return out


def fix_joints(spec: mujoco.MjSpec, fixed: Mapping[str, float]) -> mujoco.MjSpec:
    """Return a copy of ``spec`` with each named hinge removed and its body turned to the held angle.

    This is exact (no soft constraint): a held joint is gone from the model, and its body is
    rotated by the held angle about the hinge axis; its backlash hinge, if any, goes too (holding the
    link holds its play). Actuators and sensors on it go too (a held
    link 1 leaves the motor disconnected, as in the seed's free swings). Keyframes are dropped from the copy because
    their qpos no longer fit. Unknown joint names raise ModelError.
    """
    out = spec.copy()
    for key in list(out.keys):
        out.delete(key)
    for name, angle in fixed.items():
        joint = out.joint(name)
        if joint is None:
            raise ModelError(f"fixed joint {name!r}: the model has no joint of that name")
        body = joint.parent
        axis = np.asarray(joint.axis, dtype=float)
        axis = axis / np.linalg.norm(axis)
        quat = np.zeros(4)
        mujoco.mju_axisAngle2Quat(quat, axis, float(angle))
        turned = np.zeros(4)
        mujoco.mju_mulQuat(turned, np.asarray(body.quat, dtype=float), quat)
        body.quat = turned
        removed = {name}
        for actuator in list(out.actuators):
            if actuator.target == name:
                removed.add(actuator.name)
                out.delete(actuator)
        for sensor in list(out.sensors):
            if sensor.objname in removed:
                out.delete(sensor)
        out.delete(joint)
        play = out.joint(name + BACKLASH_SUFFIX)
        if play is not None:  # holding the link holds its play too
            out.delete(play)
    return out


@dataclass(frozen=True)
class Twin:
    """A compiled twin with its named addresses and its rig (twin.rig.Rig, derived from the model).

    ``fixed`` holds the angles of joints that were removed by :func:`fix_joints`; reading such a
    joint returns its held angle and zero velocity. ``joints`` are the hinges the state covers, in
    model order, held ones included (default: the rig's). The command drives the rig's first
    actuator ("the motor"); x = (joint velocities, joint angles, the motor's torque T).
    """

    model: mujoco.MjModel
    fixed: Mapping[str, float] = field(default_factory=dict)
    source: str = "<spec>"
    joints: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.joints:
            names = hinge_names(self.model)
            object.__setattr__(self, "joints", names + tuple(j for j in self.fixed if j not in names))

    @functools.cached_property
    def rig(self) -> Rig:
        """The rig of the compiled model (held joints are not in it)."""
        return rig_of(self.model)

    @classmethod
    def from_spec(
        cls, spec: mujoco.MjSpec, *, fixed: Mapping[str, float] | None = None, source: object = "<spec>"
    ) -> Twin:
        fixed = dict(fixed or {})
        joints: tuple[str, ...] = ()
        if fixed:
            joints = tuple(j.name for j in spec.joints
                           if j.type == mujoco.mjtJoint.mjJNT_HINGE and not j.name.endswith(BACKLASH_SUFFIX))  # fmt: skip
            spec = fix_joints(spec, fixed)
        return cls(model=compile_spec(spec, source=source), fixed=fixed, source=str(source), joints=joints)

    @classmethod
    def from_file(cls, path: str | Path | None = None, *, fixed: Mapping[str, float] | None = None) -> Twin:
        path = Path(path) if path is not None else DEFAULT_MODEL
        return cls.from_spec(load_spec(path), fixed=fixed, source=path)

    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the entries of x: d<joint> for each velocity, <joint> for each angle, then T."""
        return (*(f"d{j}" for j in self.joints), *self.joints, "T")

    @property
    def motor(self) -> str | None:
        """Name of the actuator the command drives (the rig's first), None when the rig has none."""
        return self.rig.actuators[0].name if self.rig.actuators else None

    # -- names -------------------------------------------------------------------------------
    def _joint(self, name: str) -> mujoco._structs._MjModelJointViews | None:
        jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        return None if jid < 0 else self.model.joint(jid)

    def has_joint(self, name: str) -> bool:
        return self._joint(name) is not None

    def qpos_adr(self, name: str) -> int:
        joint = self._joint(name)
        if joint is None:
            raise ModelError(f"{self.source}: no joint named {name!r}")
        return int(joint.qposadr[0])

    def dof_adr(self, name: str) -> int:
        joint = self._joint(name)
        if joint is None:
            raise ModelError(f"{self.source}: no joint named {name!r}")
        return int(joint.dofadr[0])

    @property
    def has_motor(self) -> bool:
        return self.motor is not None

    @property
    def actuator_id(self) -> int:
        if self.motor is None:
            raise ModelError(f"{self.source}: the model has no actuator")
        return self.rig.actuators[0].index

    @property
    def gain(self) -> float:
        """Torque per unit of the actuator's filter state (km for the first-order motor)."""
        return float(self.model.actuator(self.actuator_id).gainprm[0])

    # -- state -------------------------------------------------------------------------------
    def angle(self, data: mujoco.MjData, name: str) -> float:
        """Angle of a link as a sensor on it reads it: the hinge plus its backlash hinge, if any."""
        if name in self.fixed:
            return float(self.fixed[name])
        value = float(data.qpos[self.qpos_adr(name)])
        if self.has_joint(name + BACKLASH_SUFFIX):
            value += float(data.qpos[self.qpos_adr(name + BACKLASH_SUFFIX)])
        return value

    def velocity(self, data: mujoco.MjData, name: str) -> float:
        if name in self.fixed:
            return 0.0
        value = float(data.qvel[self.dof_adr(name)])
        if self.has_joint(name + BACKLASH_SUFFIX):
            value += float(data.qvel[self.dof_adr(name + BACKLASH_SUFFIX)])
        return value

    def torque(self, data: mujoco.MjData) -> float:
        """Motor torque T in N m at ``data``'s current state.

        For a plain first-order motor this is km * act, which is current right after ``mj_step``;
        otherwise the actuator force, which is only current after ``mj_forward``.
        """
        if self._torque_is_gain_times_act():
            return self.gain * float(data.act[int(self.model.actuator_actadr[self.actuator_id])])
        return float(data.actuator_force[self.actuator_id])

    def state(self, data: mujoco.MjData) -> np.ndarray:
        """x = (velocities, angles of ``joints``, T), shape (2 n + 1,), rad/s, rad, N m
        ((dtheta1, dtheta2, theta1, theta2, T) on the shipped model)."""
        return np.array(
            [
                *(self.velocity(data, j) for j in self.joints),
                *(self.angle(data, j) for j in self.joints),
                self.torque(data) if self.has_motor else 0.0,
            ]
        )

    def outputs(self, data: mujoco.MjData) -> np.ndarray:
        """y = the angles of ``joints`` in rad, shape (n,)."""
        return np.array([self.angle(data, j) for j in self.joints])

    def set_state(self, data: mujoco.MjData, x: np.ndarray, *, u: float = 0.0) -> None:
        """Reset ``data`` to state x = (velocities, angles, T) (see :meth:`state`) and command u.

        Backlash hinges start centred. Held joints ignore the given values. The motor torque is
        set through the actuator's filter state (T / km).
        """
        x = np.asarray(x, dtype=float)
        n = len(self.joints)
        if x.shape != (2 * n + 1,):
            raise ValueError(f"state must have shape ({2 * n + 1},), got {x.shape}")
        mujoco.mj_resetData(self.model, data)
        for i, name in enumerate(self.joints):
            if name in self.fixed:
                continue
            data.qvel[self.dof_adr(name)] = x[i]
            data.qpos[self.qpos_adr(name)] = x[n + i]
        if self.has_motor and self.model.actuator_actnum[self.actuator_id]:
            act_adr = int(self.model.actuator_actadr[self.actuator_id])
            data.act[act_adr] = x[4] / self.gain
        if self.has_motor:
            data.ctrl[self.actuator_id] = u
        mujoco.mj_forward(self.model, data)

    def initial_state_vector(self, data: mujoco.MjData) -> np.ndarray:
        """Full physics state of ``data`` as ``mujoco.rollout`` wants it."""
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        out = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, data, out, spec)
        return out

    def states_from_rollout(self, states: np.ndarray) -> np.ndarray:
        """Map ``mujoco.rollout`` full-physics states (K, nstate) to x (K, 2 n + 1) by joint name.

        Angles and velocities are read at the joints' addresses within the state layout; the torque
        is km * act when the motor is a plain first-order filter (no bias, no force limit), else
        each row goes through ``mj_forward`` and :meth:`state`.
        """
        states = np.atleast_2d(states)
        if self.has_motor and not self._torque_is_gain_times_act():
            return self._states_by_forward(states)
        qpos = self._state_offset(mujoco.mjtState.mjSTATE_QPOS)
        qvel = self._state_offset(mujoco.mjtState.mjSTATE_QVEL)
        n = len(self.joints)
        out = np.zeros((len(states), 2 * n + 1))
        for i, name in enumerate(self.joints):
            if name in self.fixed:
                out[:, n + i] = float(self.fixed[name])
                continue
            for joint in (name, name + BACKLASH_SUFFIX):
                if self.has_joint(joint):
                    out[:, i] += states[:, qvel + self.dof_adr(joint)]
                    out[:, n + i] += states[:, qpos + self.qpos_adr(joint)]
        if self.has_motor and self.model.actuator_actnum[self.actuator_id]:
            act = self._state_offset(mujoco.mjtState.mjSTATE_ACT) + int(self.model.actuator_actadr[self.actuator_id])
            out[:, 2 * n] = self.gain * states[:, act]
        return out

    def _state_offset(self, component: mujoco.mjtState) -> int:
        """Index where ``component`` starts in a full-physics state vector (components in bit order)."""
        full = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
        offset = 0
        bit = 1
        while bit < int(component):
            if full & bit:
                offset += mujoco.mj_stateSize(self.model, bit)
            bit <<= 1
        return offset

    def _torque_is_gain_times_act(self) -> bool:
        a = self.actuator_id
        m = self.model
        return (
            int(m.actuator_actnum[a]) == 1
            and int(m.actuator_dyntype[a]) in (int(mujoco.mjtDyn.mjDYN_FILTER), int(mujoco.mjtDyn.mjDYN_FILTEREXACT))
            and int(m.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED)
            and int(m.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE)
            and not m.actuator_forcelimited[a]
            and not m.actuator_actearly[a]
        )

    def _states_by_forward(self, states: np.ndarray) -> np.ndarray:
        data = mujoco.MjData(self.model)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        out = np.empty((len(states), 2 * len(self.joints) + 1))
        for k, row in enumerate(states):
            mujoco.mj_setState(self.model, data, row, spec)
            mujoco.mj_forward(self.model, data)
            out[k] = self.state(data)
        return out
