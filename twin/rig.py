"""What a rig is, read from its compiled MJCF: hinges, actuators, inertial bodies, angle convention, sensors.

:func:`rig_of` derives a :class:`Rig` from any MuJoCo model made of hinge chains, so no command
needs to know the shipped model's names. A backlash hinge (``<joint>`` + BACKLASH_SUFFIX,
the play between rotor and link) is part of the joint it belongs to, and a passive LuGre actuator
(STATIC_FRICTION_PREFIX) is an effect on its joint, not an input of the rig.

Scales, each computed at ``qpos0`` with the other joints there too:

- ``gravity_torque`` (N m): the largest static gravity torque at the hinge as it turns, m g r of
  the subtree it carries: subtree mass times the distance of the subtree's centre of mass from the
  axis times the gravity component perpendicular to the axis (a rigid subtree turning about the
  axis sweeps that torque through a full sine).
- ``inertia`` (kg m^2): the mass-matrix diagonal at the hinge, the inertia it sees (armature too).
- ``convention``: where gravity pulls the subtree in the zero pose: "up" when its centre of mass
  sits straight above the axis (theta = 0 is the upright, unstable), "down" straight below
  (hanging), "other" at any other angle, "none" when gravity exerts no torque there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from twin.errors import ModelError

BACKLASH_SUFFIX = "_backlash"
STATIC_FRICTION_PREFIX = "static_friction_"
CONVENTIONS = ("up", "down", "other", "none")
ACTUATOR_KINDS = ("torque", "filter", "other")
_ALIGNED = 1e-9  # |1 - cos| below which the centre of mass is straight above/below the axis
FILTER_DYNAMICS = (int(mujoco.mjtDyn.mjDYN_FILTER), int(mujoco.mjtDyn.mjDYN_FILTEREXACT))
"""Actuator dyntypes of a first-order filter (time constant dynprm[0]): a filtered motor's."""


@dataclass(frozen=True)
class Hinge:
    """One hinge of the rig. ``axis`` is the world-frame axis at qpos0; ``backlash`` the name of
    its play hinge ("" when none); ``sensed`` whether the MJCF has an angle sensor on it."""

    name: str
    qpos: int
    dof: int
    body: str
    axis: tuple[float, float, float]
    backlash: str
    convention: str
    gravity_torque: float
    inertia: float
    sensed: bool

    def __post_init__(self) -> None:
        if self.convention not in CONVENTIONS:
            raise ValueError(f"hinge {self.name}: convention {self.convention!r} not in {CONVENTIONS}")
        if not (self.gravity_torque >= 0 and self.inertia > 0):
            raise ValueError(f"hinge {self.name}: gravity torque {self.gravity_torque}, inertia {self.inertia}")
        if abs(math.hypot(*self.axis) - 1.0) > 1e-9:
            raise ValueError(f"hinge {self.name}: axis {self.axis} is not a unit vector")


@dataclass(frozen=True)
class Actuator:
    """One input of the rig: a torque source (gain only, no dynamics), a first-order filtered motor
    (torque = gain x filter state, time constant ``tau`` s) or another MuJoCo actuator.
    ``ctrlrange`` is None when the command is not limited."""

    name: str
    index: int
    joint: str
    kind: str
    gain: float
    tau: float | None
    ctrlrange: tuple[float, float] | None

    def __post_init__(self) -> None:
        if self.kind not in ACTUATOR_KINDS:
            raise ValueError(f"actuator {self.name}: kind {self.kind!r} not in {ACTUATOR_KINDS}")
        if (self.kind == "filter") != (self.tau is not None):
            raise ValueError(f"actuator {self.name}: a time constant belongs to a filtered motor only")


@dataclass(frozen=True)
class Rig:
    """The rig a model describes. ``joints`` in model order (backlash hinges folded into theirs),
    ``bodies`` the bodies moved by a hinge that carry mass (their inertial parameters are what
    identification can fit), ``gravity`` the model's gravity vector (m/s^2)."""

    joints: tuple[Hinge, ...]
    actuators: tuple[Actuator, ...]
    bodies: tuple[str, ...]
    gravity: tuple[float, float, float]

    def __post_init__(self) -> None:
        if not self.joints:
            raise ModelError("the model has no hinge joint: a rig is a chain of hinges")
        names = [j.name for j in self.joints]
        if len(set(names)) != len(names) or not all(names):
            raise ModelError(f"the model's hinges need distinct names, got {names}")
        for a in self.actuators:
            if a.joint not in names:
                raise ModelError(f"actuator {a.name!r} drives {a.joint or 'no joint'}, which is not a hinge of the rig")

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def actuator_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.actuators)

    @property
    def sensed(self) -> tuple[str, ...]:
        """Joints whose angle is read: those with an MJCF angle sensor, or every hinge when the
        model declares none (the data's angle columns are then the readings)."""
        named = tuple(j.name for j in self.joints if j.sensed)
        return named or self.joint_names

    @property
    def driven(self) -> tuple[str, ...]:
        """Joints an actuator acts on, in joint order."""
        acted = {a.joint for a in self.actuators}
        return tuple(j for j in self.joint_names if j in acted)

    def joint(self, name: str) -> Hinge:
        for j in self.joints:
            if j.name == name:
                return j
        raise ModelError(f"the model has no hinge {name!r}: its hinges are {', '.join(self.joint_names)}")

    def actuator(self, name: str) -> Actuator:
        for a in self.actuators:
            if a.name == name:
                return a
        known = ", ".join(self.actuator_names) or "none"
        raise ModelError(f"the model has no actuator {name!r}: its actuators are {known}")

    def actuators_on(self, joint: str) -> tuple[Actuator, ...]:
        return tuple(a for a in self.actuators if a.joint == joint)

    def state_names(self) -> tuple[str, ...]:
        """Names of x = (joint velocities, joint angles, torque of the first actuator)."""
        return (*(f"d{j}" for j in self.joint_names), *self.joint_names, "T")


def _name(model: mujoco.MjModel, obj: mujoco.mjtObj, index: int) -> str:
    return mujoco.mj_id2name(model, obj, index) or ""


def _hinges(model: mujoco.MjModel) -> list[int]:
    hinge = int(mujoco.mjtJoint.mjJNT_HINGE)
    out = []
    for j in range(model.njnt):
        name = _name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
        if int(model.jnt_type[j]) != hinge:
            continue
        if name.endswith(BACKLASH_SUFFIX) and mujoco.mj_name2id(
            model, mujoco.mjtObj.mjOBJ_JOINT, name[: -len(BACKLASH_SUFFIX)]
        ) >= 0:
            continue
        out.append(j)
    return out


def hinge_names(model: mujoco.MjModel) -> tuple[str, ...]:
    """The rig's joint names (what :func:`rig_of` lists) without computing its scales."""
    return tuple(_name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in _hinges(model))


def _convention(model: mujoco.MjModel, data: mujoco.MjData, j: int) -> tuple[str, float]:
    """(convention, largest gravity torque N m) of hinge j at qpos0."""
    body = int(model.jnt_bodyid[j])
    axis = np.array(data.xaxis[j])
    r = np.array(data.subtree_com[body]) - np.array(data.xanchor[j])
    g = np.array(model.opt.gravity, dtype=float)
    r_perp = r - (r @ axis) * axis
    g_perp = g - (g @ axis) * axis
    torque = float(model.body_subtreemass[body] * np.linalg.norm(r_perp) * np.linalg.norm(g_perp))
    if not torque > 0:
        return "none", 0.0
    cos = float(r_perp @ g_perp) / (np.linalg.norm(r_perp) * np.linalg.norm(g_perp))
    if cos < -1 + _ALIGNED:
        return "up", torque
    if cos > 1 - _ALIGNED:
        return "down", torque
    return "other", torque


def _sensed(model: mujoco.MjModel) -> set[int]:
    jointpos = int(mujoco.mjtSensor.mjSENS_JOINTPOS)
    return {int(model.sensor_objid[s]) for s in range(model.nsensor) if int(model.sensor_type[s]) == jointpos}


def _hinge(model: mujoco.MjModel, data: mujoco.MjData, mass: np.ndarray, j: int, sensed: set[int]) -> Hinge:
    name = _name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
    play = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name + BACKLASH_SUFFIX)
    convention, torque = _convention(model, data, j)
    dof = int(model.jnt_dofadr[j])
    axis = np.array(data.xaxis[j], dtype=float)
    return Hinge(
        name=name, qpos=int(model.jnt_qposadr[j]), dof=dof,
        body=_name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.jnt_bodyid[j])),
        axis=tuple(float(v) for v in axis / np.linalg.norm(axis)),  # type: ignore[arg-type]
        backlash=name + BACKLASH_SUFFIX if play >= 0 else "", convention=convention,
        gravity_torque=torque, inertia=float(mass[dof, dof]), sensed=j in sensed or play in sensed,
    )  # fmt: skip


def _actuator(model: mujoco.MjModel, a: int, joint_of: dict[int, str]) -> Actuator | None:
    name = _name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
    if name.startswith(STATIC_FRICTION_PREFIX):
        return None
    joint = ""
    if int(model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT):
        joint = joint_of.get(int(model.actuator_trnid[a, 0]), "")
    fixed_gain = int(model.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED)
    no_bias = int(model.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE)
    dyn = int(model.actuator_dyntype[a])
    gain = float(model.actuator_gainprm[a, 0] * model.actuator_gear[a, 0])
    kind = "other"
    if fixed_gain and no_bias and dyn == int(mujoco.mjtDyn.mjDYN_NONE):
        kind = "torque"
    elif fixed_gain and no_bias and dyn in FILTER_DYNAMICS:
        kind = "filter"
    limited = bool(model.actuator_ctrllimited[a])
    lo, hi = (float(v) for v in model.actuator_ctrlrange[a])
    return Actuator(name=name, index=a, joint=joint, kind=kind, gain=gain,
                    tau=float(model.actuator_dynprm[a, 0]) if kind == "filter" else None,
                    ctrlrange=(lo, hi) if limited else None)  # fmt: skip


def rig_of(source: mujoco.MjModel | mujoco.MjSpec) -> Rig:
    """The :class:`Rig` of a compiled model (or of a spec, compiled here). Raises ModelError for a
    model without hinges or with an actuator on something other than one of its hinges."""
    model = source.compile() if isinstance(source, mujoco.MjSpec) else source
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, mass)
    sensed = _sensed(model)
    hinges = [_hinge(model, data, mass, j, sensed) for j in _hinges(model)]
    joint_of = {}
    for j in range(model.njnt):
        name = _name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
        joint_of[j] = name[: -len(BACKLASH_SUFFIX)] if name.endswith(BACKLASH_SUFFIX) else name
    actuators = [a for a in (_actuator(model, k, joint_of) for k in range(model.nu)) if a is not None]
    moved = {int(model.jnt_bodyid[j]) for j in range(model.njnt)}
    bodies = tuple(
        _name(model, mujoco.mjtObj.mjOBJ_BODY, b)
        for b in range(1, model.nbody)
        if model.body_mass[b] > 0 and _moved(model, b, moved)
    )
    return Rig(joints=tuple(hinges), actuators=tuple(actuators), bodies=bodies,
               gravity=tuple(float(v) for v in model.opt.gravity))  # type: ignore[arg-type]


def _moved(model: mujoco.MjModel, body: int, moved: set[int]) -> bool:
    while body > 0:
        if body in moved:
            return True
        body = int(model.body_parentid[body])
    return False
