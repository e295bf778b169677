"""The library of physical effects a model of the rig may lack: add them to an MjSpec, read them back.

Each :class:`Effect` is a card (physics, signature in data, how it enters the MJCF) plus its unit,
where it may go and its typical size. :func:`add_effect` writes one into a spec in place,
:func:`effect_value` reads its current size (0 when absent), :func:`effects_present` lists them.
Setting an effect that is already present updates its size; value 0 removes it.

How each effect is stored (native MJCF where MuJoCo has it):

- ``dry_friction``: joint ``frictionloss`` (N m), MuJoCo's dry-friction constraint (it sticks).
- ``quadratic_drag``: the second joint damping coefficient b of ``damping="a b c"``,
  f = -(a v + b v|v| + c v^3) (N m s^2/rad^2).
- ``armature``: joint ``armature`` (kg m^2): rotor inertia reflected to the joint.
- ``delay``: actuator ``delay`` (s) with a ``nsample`` ring buffer of the command and linear
  interpolation, so the delay is a continuous parameter (the shortest delay MuJoCo can apply is one
  timestep, see the MuJoCo "Delays" docs; smaller values act as one timestep).
- ``backlash``: a second hinge ``<joint>_backlash`` on the same body and axis, limited to
  +/- gap (rad). The original hinge becomes the motor's rotor, the new one the play between rotor
  and link; a sensor on the link reads the sum (twin.model.BACKLASH_SUFFIX). The rotor needs an
  inertia of its own: a share ``r`` of the body's inertia about the axis is moved into ``armature``
  on the driven hinge (and taken off the body, so with the gap closed the dynamics are the
  original ones). ``r`` is chosen so that the joint's damping b acting on the rotor alone is
  stable under RK4: b h / r <= 2 (the real-axis RK4 limit is 2.785), and at least a quarter of the
  body inertia; at most 90% of it. For the shipped model r = 0.0067 kg m^2 (58% of I1 + m2 l1^2 ...,
  fast rotor pole -800 rad/s). ``r`` is recorded in the custom numeric
  ``effect_backlash_rotor_<joint>`` so that removing the backlash restores the body exactly. The limit
  uses solref (4 h, 1): MuJoCo wants the time constant at least 2 timesteps. NOTE: a reader of the
  body inertia (twin.parameters.read_parameters) sees the link's share only; the link-1 inertia
  of the full drive is that plus ``r``.
- ``static_friction``: LuGre friction (stiction with a Stribeck drop to the Coulomb level) as a
  passive ``<dcmotor>`` actuator ``static_friction_<joint>`` on the joint (MuJoCo's native LuGre,
  one bristle state). The value is the breakaway torque Fs (N m); the Coulomb level is Fs / 2,
  the Stribeck velocity 0.1 rad/s and the bristle stiffness Fs / 0.02 rad (pre-sliding deflection
  0.02 rad; stiffer bristles are not stable under RK4 at the twin's 2.5 ms). The motor constant is
  a negligible 1e-9 N m/A so the passive motor adds no back-EMF braking. The Stribeck velocity and
  the deflection are the effect's shape (twin.shapes); a new size keeps them.
- non-MJCF effects, as custom numerics read by identification.experiments:
  ``deadband`` = ``effect_deadband_<actuator>`` (command units),
  ``sensor_offset`` = ``effect_offset_<joint>`` (rad),
  ``sensor_deadzone`` = ``effect_deadzone_<joint>`` "lo hi w": the value is the band width w
  (rad), starting at the seed's 0.47 pi of the wrapped [0, 2 pi) angle, so hi = lo + w (the seed's
  band is 0.11 pi = 0.346 rad wide). w is stored as the third number so that it reads back exactly.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import mujoco
import numpy as np

from twin.errors import ModelError, show
from twin.model import load_spec
from twin.rig import BACKLASH_SUFFIX, STATIC_FRICTION_PREFIX, Rig, rig_of

_JOINT, _ACTUATOR, _SENSOR = "joint", "actuator", "sensor"

DEADZONE_START = 0.47 * math.pi  # rad, lower edge of the seed's sensor dead zone (2.2)
BACKLASH_ROTOR_PREFIX = "effect_backlash_rotor_"
_LUGRE_COULOMB_RATIO = 0.5
_LUGRE_STRIBECK = 0.1  # rad/s
_LUGRE_DEFLECTION = 0.02  # rad of bristle deflection at breakaway
_DCMOTOR_K = 1e-9  # N m/A: passive motor with (practically) no back-EMF
_RK4_MARGIN = 2.0  # b h / r bound for the backlash rotor (RK4 real-axis limit 2.785)


_Source = Rig | mujoco.MjSpec | mujoco.MjModel | None
"""Where an effect's places and scales come from: a rig, a model or spec (whose stated ranges
count), or None for the shipped model."""
_HINGE, _DRIVEN, _ACTUATORS, _SENSED = "hinge", "driven", "actuator", "sensed"
_FIRST, _LAST, _FIRST_DRIVEN = "first", "last", "first driven"
_GRAVITY, _INERTIA, _DRAG = "gravity", "inertia", "drag"
TYPICAL_PREFIX = "effect_typical_"
"""A custom numeric ``effect_typical_<effect>_<joint>`` = "lo hi" states an effect's plausible
range on one joint or actuator of a model; it overrides the range derived from the rig's scales."""

_FRICTION_RANGE = (1e-3, 0.2)
"""Dry friction relative to the joint's gravity torque scale G (twin.rig.Hinge.gravity_torque):
F / G is the sine of the angle off the bottom within which the link sticks. Below 1e-3 (0.06
degrees, under one count of a 12-bit angle sensor) it is not seen; above 0.2 (11 degrees) the link
hardly swings, a range a rig built as a pendulum does not reach without a geared motor on it."""
_DRAG_AMPLITUDE = 1.0
"""rad: the swing amplitude that sets the velocity scale of quadratic drag. A drag torque b v^2
compared to the gravity torque G at v = w A, with the joint's natural frequency w^2 = G / M, is
b A^2 / M: a drag coefficient's scale is M / A^2, the inertia the joint sees over the amplitude
squared, whatever the gravity torque (the relative range is the energy lost per radian of swing)."""


@dataclass(frozen=True)
class Effect:
    """One candidate physical effect: its card, unit, where it may go and its typical size.

    ``target`` is what it attaches to: "joint" (a hinge), "actuator" or "sensor" (the reading of a
    joint). Where it may go comes from the rig (twin.rig): ``places`` is "hinge" (every hinge),
    "driven" (the hinges an actuator drives), "actuator" (every actuator) or "sensed" (every
    joint whose angle is read); ``default`` picks the place used when none is given ("first",
    "last" or "first driven" of those). The typical size (low, high) on a place is ``relative``
    times the rig's scale there: ``scale`` "gravity" (the joint's gravity torque, N m), "inertia"
    (the inertia it sees, kg m^2), "drag" (that inertia over _DRAG_AMPLITUDE^2) or "" (an angle,
    a time or a command: ``relative`` is the range itself). A model may state a range with a custom
    numeric (TYPICAL_PREFIX). ``interacts`` lists the identifiable parameters a refit with this
    effect should free as well. ``generalizes`` names a simpler effect this one contains as a
    special case (LuGre static friction contains Coulomb friction: breakaway = Coulomb level, no
    Stribeck drop, rigid bristles).
    """

    name: str
    title: str
    unit: str
    meaning: str
    target: str
    places: str
    default: str
    relative: tuple[float, float]
    physics: str
    signature: str
    mjcf: str
    scale: str = ""
    interacts: tuple[str, ...] = ()
    native: bool = True
    signed: bool = False
    extra: Mapping[str, float] = field(default_factory=dict)
    generalizes: str = ""

    def __post_init__(self) -> None:
        if self.target not in (_JOINT, _ACTUATOR, _SENSOR):
            raise ValueError(f"effect {self.name}: target {self.target!r} is not joint/actuator/sensor")
        if self.places not in (_HINGE, _DRIVEN, _ACTUATORS, _SENSED) or self.default not in (_FIRST, _LAST, _FIRST_DRIVEN):
            raise ValueError(f"effect {self.name}: places {self.places!r} / default {self.default!r} unknown")
        if (self.places == _ACTUATORS) != (self.target == _ACTUATOR):
            raise ValueError(f"effect {self.name}: an actuator effect goes on actuators, the others on joints")
        if self.scale not in ("", _GRAVITY, _INERTIA, _DRAG):
            raise ValueError(f"effect {self.name}: scale {self.scale!r} unknown")
        lo, hi = self.relative
        if not 0 < lo <= hi:
            raise ValueError(f"effect {self.name}: bad typical range ({lo}, {hi})")

    def joints_on(self, source: _Source = None) -> tuple[str, ...]:
        """The joints (or actuators) of ``source``'s rig this effect may go on (None: the shipped model)."""
        return _places(self, _rig(source))

    def default_on(self, source: _Source = None) -> str:
        """The place used when none is given, on ``source``'s rig; ModelError when there is none."""
        rig = _rig(source)
        places = _places(self, rig)
        if self.default == _FIRST_DRIVEN:
            places = tuple(p for p in places if p in rig.driven) or places
        if not places:
            raise ModelError(f"effect {self.name}: the model has no {self.places} to put it on")
        return places[-1] if self.default == _LAST else places[0]

    @property
    def joints(self) -> tuple[str, ...]:
        """:meth:`joints_on` the shipped model."""
        return self.joints_on()

    @property
    def default_joint(self) -> str:
        """:meth:`default_on` the shipped model."""
        return self.default_on()

    def typical_range(self, joint: str | None = None, source: _Source = None) -> tuple[float, float]:
        """(low, high) plausible size on ``joint`` of ``source`` (None: the shipped model; joint None:
        the default place). A range the model states (TYPICAL_PREFIX) wins over the derived one."""
        spec_or_model = _source_model(source)
        rig = _rig(spec_or_model)
        where = joint or self.default_on(rig)
        stated = _View(spec_or_model).numeric(f"{TYPICAL_PREFIX}{self.name}_{where}") if spec_or_model is not None else None
        if stated is not None:
            if len(stated) != 2 or not 0 < stated[0] <= stated[1]:
                raise ModelError(f"custom numeric {TYPICAL_PREFIX}{self.name}_{where} = {stated.tolist()}: "
                                 "expected two numbers 0 < lo <= hi")  # fmt: skip
            return float(stated[0]), float(stated[1])
        lo, hi = self.relative
        if not self.scale:
            return lo, hi
        scale = _scale(self, rig, where)
        return lo * scale, hi * scale


def _source_model(source: _Source) -> mujoco.MjSpec | mujoco.MjModel | None:
    """The model behind ``source`` (the shipped one for None), or None for a bare Rig."""
    if source is None:
        return load_spec()
    return None if isinstance(source, Rig) else source


def _rig(source: _Source) -> Rig:
    return source if isinstance(source, Rig) else rig_of(_source_model(source))


def _places(effect: Effect, rig: Rig) -> tuple[str, ...]:
    if effect.places == _ACTUATORS:
        return rig.actuator_names
    if effect.places == _DRIVEN:
        return rig.driven
    if effect.places == _SENSED:
        return rig.sensed
    return rig.joint_names


def _scale(effect: Effect, rig: Rig, where: str) -> float:
    """The rig's scale of ``effect`` on joint ``where``: see Effect and _FRICTION_RANGE/_DRAG_AMPLITUDE."""
    hinge = rig.joint(where)
    if effect.scale == _INERTIA:
        return hinge.inertia
    if effect.scale == _DRAG:
        return hinge.inertia / _DRAG_AMPLITUDE**2
    if hinge.gravity_torque > 0:
        return hinge.gravity_torque
    reach = [abs(a.gain) * max(abs(v) for v in (a.ctrlrange or (1.0, 1.0))) for a in rig.actuators_on(where)]
    if not any(reach):
        raise ModelError(f"effect {effect.name} on {where!r}: gravity exerts no torque there and no actuator "
                         f"drives it, so its size has no scale; state it as custom numeric "
                         f"{TYPICAL_PREFIX}{effect.name}_{where} = \"lo hi\"")  # fmt: skip
    return max(reach)


EFFECTS: dict[str, Effect] = {
    e.name: e
    for e in (
        Effect(
            name="dry_friction",
            title="Dry (Coulomb) friction",
            unit="N m",
            meaning="friction torque opposing motion, independent of speed; holds the joint below it",
            target=_JOINT,
            places=_HINGE,
            default=_LAST,
            scale=_GRAVITY,
            relative=_FRICTION_RANGE,
            physics="Bearing and brush friction: a torque of fixed size against the direction of motion, "
            "and enough torque to hold the joint still while the applied torque stays below it.",
            signature="Free-swing amplitude decays linearly (not exponentially) and the link stops at a "
            "finite angle off the equilibrium; residual jumps at velocity reversals; in closed loop a "
            "steady offset (theta1 ~ -theta2 for friction between the links).",
            mjcf='joint frictionloss="F" (MuJoCo\'s dry-friction constraint)',
            interacts=("b1", "b2"),
        ),
        Effect(
            name="static_friction",
            title="Static (Stribeck) friction, LuGre",
            unit="N m",
            meaning="breakaway torque Fs; sliding friction drops to Fs/2 above ~0.1 rad/s",
            target=_JOINT,
            places=_HINGE,
            default=_LAST,
            scale=_GRAVITY,
            relative=_FRICTION_RANGE,
            physics="Stiction: more torque is needed to start the joint moving than to keep it moving; "
            "the friction falls from the breakaway level to the Coulomb level as speed grows "
            "(Stribeck effect), with elastic pre-sliding below breakaway.",
            signature="Stick-slip: the link sticks near turning points longer than Coulomb friction "
            "predicts, then jumps; free swings stop earlier and more abruptly; residual peaks at "
            "low speed.",
            mjcf='passive <dcmotor joint="J" input="" lugre="s0 0 Fs/2 Fs 0.1"/> (MuJoCo\'s LuGre model)',
            interacts=("b1", "b2"),
            generalizes="dry_friction",
        ),
        Effect(
            name="quadratic_drag",
            title="Quadratic (air) drag",
            unit="N m s^2/rad^2",
            meaning="coefficient b of the drag torque -b v|v|",
            target=_JOINT,
            places=_HINGE,
            default=_LAST,
            scale=_DRAG,
            relative=(1e-3, 0.1),
            physics="Aerodynamic drag on a moving link grows with the square of its speed.",
            signature="Free-swing decay rate grows with amplitude: large swings lose energy fast, small "
            "ones barely decay (viscous damping decays at one rate, dry friction linearly).",
            mjcf='joint damping="a b 0": the second (quadratic) coefficient b',
            interacts=("b1", "b2"),
        ),
        Effect(
            name="armature",
            title="Rotor inertia (armature)",
            unit="kg m^2",
            meaning="extra inertia reflected to the joint, not felt by gravity",
            target=_JOINT,
            places=_HINGE,
            default=_FIRST_DRIVEN,
            scale=_INERTIA,
            relative=(2e-3, 0.5),
            physics="The motor's rotor (times the gear ratio squared) adds inertia to the joint that "
            "does not carry the link's mass, so it changes the inertia without changing gravity.",
            signature="Motor responses are slower than the fitted P1 predicts while the swing "
            "frequencies of the links (gravity over inertia) look right; residual correlated with "
            "angular acceleration.",
            mjcf='joint armature="r"',
            interacts=("P1", "b1", "km"),
        ),
        Effect(
            name="backlash",
            title="Backlash between motor and link",
            unit="rad",
            meaning="half-width of the play: the link moves +/- gap relative to the rotor",
            target=_JOINT,
            places=_DRIVEN,
            default=_FIRST,
            relative=(0.005, 0.1),
            physics="Play in the coupling (gears, a loose hub): when the motor reverses, it turns "
            "through the gap before it pushes the link again; meanwhile the link swings freely.",
            signature="Dead time and hysteresis at motor reversals: the driven link lags the command for a "
            "moment each time u changes sign; residual peaks right after reversals; the link wobbles "
            "within the gap at rest.",
            mjcf='a second hinge "<joint>_backlash" on the joint\'s body, limited to range="-gap gap"; the rotor '
            "inertia as armature on the joint",
            interacts=("P1", "b1", "km"),
        ),
        Effect(
            name="delay",
            title="Transport delay on the motor",
            unit="s",
            meaning="time between a command and the motor acting on it",
            target=_ACTUATOR,
            places=_ACTUATORS,
            default=_FIRST,
            relative=(0.0025, 0.05),
            physics="Communication, driver and sampling latency: the motor acts on the command of a "
            "few milliseconds ago.",
            signature="Input-residual cross-correlation peaks at a positive lag; responses to steps "
            "start late by a constant time; a phase lag growing with frequency in chirps.",
            mjcf='actuator nsample="n" delay="d" interp="linear"',
            interacts=("tau_e", "km"),
        ),
        Effect(
            name="deadband",
            title="Motor dead band",
            unit="command units",
            meaning="commands with |u| below d do nothing; above, the motor gets sign(u)(|u| - d)",
            target=_ACTUATOR,
            places=_ACTUATORS,
            default=_FIRST,
            relative=(0.005, 0.1),
            physics="The driver (or the motor's own stiction) ignores small commands.",
            signature="Small commands produce no motion; the response to large commands is as if the "
            "gain were slightly lower; residual correlated with sign(u) when |u| is small.",
            mjcf="custom numeric effect_deadband_<actuator> (applied to the command in "
            "identification.experiments; MuJoCo has no dead-band element)",
            interacts=("km",),
            native=False,
        ),
        Effect(
            name="sensor_deadzone",
            title="Sensor dead zone",
            unit="rad",
            meaning="width of the band of the wrapped angle, from 0.47 pi up, where the reading is clamped",
            target=_SENSOR,
            places=_SENSED,
            default=_LAST,
            relative=(0.1, 0.5),
            physics="The potentiometer's track has a gap (seed 2.2): over a band of angles the output "
            "does not change.",
            signature="Flat readings in a fixed band of the wrapped angle, in every run that crosses "
            "it; residual concentrated there.",
            mjcf='custom numeric effect_deadzone_<joint> = "lo hi w" (rad; applied to the reading in '
            "identification.experiments)",
            native=False,
        ),
        Effect(
            name="sensor_offset",
            title="Sensor offset",
            unit="rad",
            meaning="constant added to the reading (a calibration error)",
            target=_SENSOR,
            places=_SENSED,
            default=_FIRST,
            relative=(0.005, 0.1),
            physics="A calibration off by a constant: the sensor's zero is not the true upright.",
            signature="A constant residual in the affected angle in every run, also at rest; free swings "
            "settle off the expected equilibrium by the same amount.",
            mjcf="custom numeric effect_offset_<joint> (rad; added to the reading in "
            "identification.experiments)",
            native=False,
            signed=True,
        ),
    )
}


# -- helpers --------------------------------------------------------------------------------------
def _effect(name: str) -> Effect:
    try:
        return EFFECTS[name]
    except KeyError:
        raise ModelError(f"unknown effect {name!r}: known are {', '.join(EFFECTS)}") from None


def _numeric_spec(spec: mujoco.MjSpec, name: str) -> mujoco.MjsNumeric | None:
    for numeric in spec.numerics:
        if numeric.name == name:
            return numeric
    return None


def _set_numeric(spec: mujoco.MjSpec, name: str, data: list[float] | None) -> None:
    numeric = _numeric_spec(spec, name)
    if data is None:
        if numeric is not None:
            spec.delete(numeric)
        return
    if numeric is None:
        spec.add_numeric(name=name, data=data, size=len(data))
    else:
        numeric.data = data
        numeric.size = len(data)


def _hinge(spec: mujoco.MjSpec, name: str, effect: str) -> mujoco.MjsJoint:
    joint = spec.joint(name)
    if joint is None:
        raise ModelError(f"effect {effect}: the model has no joint {name!r}")
    if joint.type != mujoco.mjtJoint.mjJNT_HINGE:
        raise ModelError(f"effect {effect}: joint {name!r} is not a hinge")
    return joint


def _actuator(spec: mujoco.MjSpec, name: str, effect: str) -> mujoco.MjsActuator:
    actuator = spec.actuator(name)
    if actuator is None:
        raise ModelError(f"effect {effect}: the model has no actuator {name!r}")
    return actuator


def _joint_names(spec: mujoco.MjSpec) -> list[str]:
    return [j.name for j in spec.joints]


def _qpos_layout(spec: mujoco.MjSpec) -> dict[str, tuple[int, int]]:
    """joint name -> (qpos address, qpos size), from a key-free compiled copy."""
    probe = spec.copy()
    for key in list(probe.keys):
        probe.delete(key)
    model = probe.compile()
    out = {}
    for jid in range(model.njnt):
        jtype = int(model.jnt_type[jid])
        size = {0: 7, 1: 4, 2: 1, 3: 1}[jtype]
        out[mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, jid)] = (int(model.jnt_qposadr[jid]), size)
    return out


def _relayout_keys(spec: mujoco.MjSpec, before: dict[str, tuple[int, int]]) -> None:
    """Map every keyframe's qpos from the layout ``before`` to the spec's current one, by joint name.

    New joints get 0 (their reference position); velocities of new joints are 0 as well; act is
    cleared if its size no longer fits (MuJoCo then starts activations at 0).
    """
    if not len(spec.keys):
        return
    after = _qpos_layout(spec)
    nq = sum(size for _, size in after.values())
    for key in spec.keys:
        old_q = np.asarray(key.qpos, dtype=float)
        old_v = np.asarray(key.qvel, dtype=float)
        new_q = np.zeros(nq)
        new_v = np.zeros(nq) if len(old_v) else None
        for name, (adr, size) in after.items():
            if name in before and len(old_q):
                oadr, osize = before[name]
                if osize == size and oadr + size <= len(old_q):
                    new_q[adr : adr + size] = old_q[oadr : oadr + size]
                    if new_v is not None and size == 1 and oadr < len(old_v):
                        new_v[adr] = old_v[oadr]
        if len(old_q):
            key.qpos = new_q.tolist()
        if new_v is not None:
            key.qvel = new_v.tolist()
        key.act = []


def _axis_inertia(body: mujoco.MjsBody, axis: np.ndarray, effect: str) -> int:
    """Index (0, 1, 2) of the body's principal inertia along the hinge axis."""
    full = np.asarray(body.fullinertia, dtype=float)
    if np.isfinite(full[0]):
        raise ModelError(f"effect {effect}: body {body.name!r} has a full inertia; need diaginertia")
    quat = np.asarray(body.iquat, dtype=float)
    if not np.allclose(quat, [1, 0, 0, 0]):
        raise ModelError(f"effect {effect}: body {body.name!r} has a rotated inertial frame")
    unit = np.abs(axis) / np.linalg.norm(axis)
    index = int(np.argmax(unit))
    if unit[index] < 1 - 1e-9:
        raise ModelError(f"effect {effect}: hinge axis {axis.tolist()} is not along a principal axis")
    return index


def _backlash_rotor(spec: mujoco.MjSpec, joint: mujoco.MjsJoint) -> float:
    body = joint.parent
    index = _axis_inertia(body, np.asarray(joint.axis, dtype=float), "backlash")
    inertia = float(body.inertia[index])
    damping = float(joint.damping[0])
    h = float(spec.option.timestep)
    rotor = max(0.25 * inertia, damping * h / _RK4_MARGIN)
    if rotor > 0.9 * inertia:
        raise ModelError(
            f"effect backlash: joint {joint.name!r} damping {damping} needs a rotor inertia of {rotor:.3g} "
            f"kg m^2 for RK4 at {h} s, more than 90% of the body's {inertia:.3g}"
        )
    return rotor


def _triangle(inertia: list[float], index: int) -> list[float]:
    """``inertia`` (principal moments) with the two moments off the hinge axis ``index`` raised to
    their larger one when the link share left on the axis breaks A + B >= C (a slender link whose
    axis moment lost the rotor): only the hinge-axis moment enters the dynamics of a chain of
    parallel hinges, so the others need only make the tensor physical."""
    others = [k for k in range(3) if k != index]
    a, b = (inertia[k] for k in others)
    if a + b >= inertia[index] and abs(a - b) <= inertia[index]:
        return inertia
    out = list(inertia)
    for k in others:
        out[k] = max(a, b)
    return out


def _set_backlash(spec: mujoco.MjSpec, name: str, gap: float) -> None:
    joint = _hinge(spec, name, "backlash")
    if name.endswith(BACKLASH_SUFFIX):
        raise ModelError(f"effect backlash: {name!r} is itself a backlash hinge")
    play_name = name + BACKLASH_SUFFIX
    play = spec.joint(play_name)
    rotor_key = BACKLASH_ROTOR_PREFIX + name
    body = joint.parent
    if gap == 0:
        if play is None:
            return
        before = _qpos_layout(spec)
        spec.compile()  # MjSpec.delete checks keyframes against the last compiled sizes (a fresh copy has none)
        rotor_numeric = _numeric_spec(spec, rotor_key)
        rotor = float(rotor_numeric.data[0]) if rotor_numeric is not None else 0.0
        index = _axis_inertia(body, np.asarray(joint.axis, dtype=float), "backlash")
        inertia = list(body.inertia)
        inertia[index] += rotor
        others = [k for k in range(3) if k != index]
        if sum(inertia[k] for k in others) < inertia[index]:
            # the link share was rewritten on all axes (twin.parameters.write_parameters): only the
            # hinge-axis moment enters the planar dynamics, so the others follow it, as in the twin
            for k in others:
                inertia[k] = inertia[index]
        body.inertia = inertia
        joint.armature = max(0.0, float(joint.armature) - rotor)
        spec.delete(play)
        _set_numeric(spec, rotor_key, None)
        _relayout_keys(spec, before)
        return
    if play is None:
        before = _qpos_layout(spec)
        rotor = _backlash_rotor(spec, joint)
        index = _axis_inertia(body, np.asarray(joint.axis, dtype=float), "backlash")
        inertia = list(body.inertia)
        inertia[index] -= rotor
        body.inertia = _triangle(inertia, index)
        joint.armature = float(joint.armature) + rotor
        play = body.add_joint(
            name=play_name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(joint.axis), pos=list(joint.pos)
        )
        play.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        play.solref_limit = [4 * float(spec.option.timestep), 1.0]
        _set_numeric(spec, rotor_key, [rotor])
        play.range = [-gap, gap]
        _relayout_keys(spec, before)
        return
    play.range = [-gap, gap]


def _lugre(fs: float, stribeck: float, deflection: float) -> list[float]:
    """MuJoCo's dcmotor ``lugre`` (bristle stiffness, bristle damping, Coulomb level, breakaway,
    Stribeck velocity) of a breakaway ``fs`` (N m) with its shape."""
    return [fs / deflection, 0.0, _LUGRE_COULOMB_RATIO * fs, fs, stribeck]


def static_friction_shape(spec: mujoco.MjSpec, joint: str) -> tuple[float, float]:
    """(Stribeck velocity rad/s, bristle deflection at breakaway rad) of the static friction on
    ``joint``; ModelError when the joint has none."""
    actuator = spec.actuator(STATIC_FRICTION_PREFIX + joint)
    if actuator is None:
        raise ModelError(f"effect static_friction: the model has none on {joint!r}")
    return float(actuator.biasprm[5]), float(actuator.biasprm[4]) / float(actuator.dynprm[5])


def set_static_friction_shape(spec: mujoco.MjSpec, joint: str, *, stribeck: float, deflection: float) -> None:
    """Set the shape of the static friction on ``joint`` in place, its breakaway kept."""
    if not (stribeck > 0 and deflection > 0 and math.isfinite(stribeck) and math.isfinite(deflection)):
        raise ModelError(f"effect static_friction on {joint!r}: Stribeck velocity {stribeck!r} rad/s and bristle "
                         f"deflection {deflection!r} rad must be positive numbers")  # fmt: skip
    static_friction_shape(spec, joint)
    actuator = spec.actuator(STATIC_FRICTION_PREFIX + joint)
    _passive_lugre(actuator, _lugre(float(actuator.biasprm[4]), stribeck, deflection))


def _passive_lugre(actuator: mujoco.MjsActuator, lugre: list[float]) -> None:
    """Make ``actuator`` the passive dcmotor carrying LuGre friction ``lugre`` (no back-EMF)."""
    actuator.set_to_dcmotor(motorconst=[_DCMOTOR_K, 0.0], resistance=1.0, lugre=lugre, ctrlspec=0)


def _set_static_friction(spec: mujoco.MjSpec, name: str, fs: float) -> None:
    _hinge(spec, name, "static_friction")
    actuator_name = STATIC_FRICTION_PREFIX + name
    actuator = spec.actuator(actuator_name)
    if fs == 0:
        if actuator is not None:
            before = _qpos_layout(spec)
            spec.delete(actuator)
            _relayout_keys(spec, before)
        return
    stribeck, deflection = static_friction_shape(spec, name) if actuator is not None else (_LUGRE_STRIBECK, _LUGRE_DEFLECTION)
    lugre = _lugre(fs, stribeck, deflection)
    if actuator is None:
        before = _qpos_layout(spec)
        actuator = spec.add_actuator(name=actuator_name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        _passive_lugre(actuator, lugre)
        actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        _relayout_keys(spec, before)
    else:
        _passive_lugre(actuator, lugre)
    _set_numeric(spec, "effect_static_friction_" + name, [fs])


def _set_delay(spec: mujoco.MjSpec, name: str, delay: float) -> None:
    actuator = _actuator(spec, name, "delay")
    if delay == 0:
        actuator.delay = 0.0
        actuator.nsample = 0
        return
    h = float(spec.option.timestep)
    actuator.nsample = math.ceil(delay / h - 1e-9) + 2
    actuator.delay = float(delay)
    actuator.interp = 1  # linear: the delay acts continuously, not in whole timesteps


# -- public API -----------------------------------------------------------------------------------
def add_effect(spec: mujoco.MjSpec, name: str, value: float, *, joint: str | None = None) -> None:
    """Add effect ``name`` of size ``value`` (its unit, see EFFECTS) on ``joint`` to ``spec`` in place.

    ``joint`` is a hinge name for joint and sensor effects, an actuator name for actuator effects
    (default: the effect's default place on ``spec``'s rig). An effect already present gets the new size; 0 removes it.
    Negative sizes are refused except for the sensor offset. Raises ModelError for unknown names.
    """
    effect = _effect(name)
    where = joint or effect.default_on(spec)
    value = float(value)
    if not math.isfinite(value):
        raise ModelError(f"effect {name}: value {show(value)} must be finite")
    if value < 0 and not effect.signed:
        raise ModelError(f"effect {name}: value {show(value)} must be >= 0 ({effect.unit})")
    if effect.target == _SENSOR and where not in _joint_names(spec):
        raise ModelError(f"effect {name}: the model has no joint {where!r}")
    if name == "dry_friction":
        _hinge(spec, where, name).frictionloss = value
    elif name == "quadratic_drag":
        hinge = _hinge(spec, where, name)
        damping = list(hinge.damping)
        damping[1] = value
        hinge.damping = damping
    elif name == "armature":
        hinge = _hinge(spec, where, name)
        rotor = _numeric_spec(spec, BACKLASH_ROTOR_PREFIX + where)
        hinge.armature = value + (float(rotor.data[0]) if rotor is not None else 0.0)
    elif name == "backlash":
        _set_backlash(spec, where, value)
    elif name == "static_friction":
        _set_static_friction(spec, where, value)
        if value == 0:
            _set_numeric(spec, "effect_static_friction_" + where, None)
    elif name == "delay":
        _set_delay(spec, where, value)
    elif name == "deadband":
        _actuator(spec, where, name)
        _set_numeric(spec, f"effect_deadband_{where}", [value] if value else None)
    elif name == "sensor_offset":
        _set_numeric(spec, f"effect_offset_{where}", [value] if value else None)
    elif name == "sensor_deadzone":
        if value >= 2 * math.pi - DEADZONE_START:
            raise ModelError(f"effect {name}: width {value} rad runs past 2 pi from {DEADZONE_START:.4f}")
        data = [DEADZONE_START, DEADZONE_START + value, value] if value else None
        _set_numeric(spec, f"effect_deadzone_{where}", data)
    else:  # pragma: no cover - the registry and this switch are kept in step
        raise ModelError(f"effect {name}: no writer")


def _model_numeric(model: mujoco.MjModel, name: str) -> np.ndarray | None:
    nid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if nid < 0:
        return None
    adr, size = int(model.numeric_adr[nid]), int(model.numeric_size[nid])
    return np.array(model.numeric_data[adr : adr + size])


class _View:
    """Uniform read access to an MjSpec or an MjModel for :func:`effect_value`."""

    def __init__(self, source: mujoco.MjSpec | mujoco.MjModel) -> None:
        self.spec = source if isinstance(source, mujoco.MjSpec) else None
        self.model = source if isinstance(source, mujoco.MjModel) else None

    def numeric(self, name: str) -> np.ndarray | None:
        if self.spec is not None:
            numeric = _numeric_spec(self.spec, name)
            return None if numeric is None else np.asarray(numeric.data, dtype=float)
        return _model_numeric(self.model, name)

    def has_joint(self, name: str) -> bool:
        if self.spec is not None:
            return self.spec.joint(name) is not None
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name) >= 0

    def joint(self, name: str, field_name: str) -> np.ndarray:
        if self.spec is not None:
            joint = self.spec.joint(name)
            if joint is None:
                raise ModelError(f"the model has no joint {name!r}")
            if field_name == "range":
                return np.asarray(joint.range, dtype=float)
            return np.atleast_1d(np.asarray(getattr(joint, field_name), dtype=float))
        jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise ModelError(f"the model has no joint {name!r}")
        dof = int(self.model.jnt_dofadr[jid])
        if field_name == "range":
            return np.array(self.model.jnt_range[jid])
        if field_name == "damping":
            return np.concatenate([[self.model.dof_damping[dof]], self.model.dof_dampingpoly[dof]])
        return np.atleast_1d(np.array(getattr(self.model, "dof_" + field_name)[dof]))

    def actuator(self, name: str) -> tuple[bool, float]:
        """(exists, delay s)."""
        if self.spec is not None:
            act = self.spec.actuator(name)
            return (act is not None, float(act.delay) if act is not None else 0.0)
        aid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        if aid < 0:
            return False, 0.0
        return True, float(self.model.actuator_delay[aid])


def effect_value(
    spec_or_model: mujoco.MjSpec | mujoco.MjModel, name: str, *, joint: str | None = None
) -> float:
    """Current size of effect ``name`` on ``joint`` (unit as in EFFECTS), 0 when absent.

    Works on an MjSpec or a compiled MjModel. A joint or actuator the model lacks reads 0.
    """
    effect = _effect(name)
    where = joint or effect.default_on(spec_or_model)
    view = _View(spec_or_model)

    def numeric0(key: str, index: int = 0) -> float:
        data = view.numeric(key)
        return float(data[index]) if data is not None and len(data) > index else 0.0

    if name in ("dry_friction", "quadratic_drag", "armature", "backlash") and not view.has_joint(where):
        return 0.0
    if name == "dry_friction":
        return float(view.joint(where, "frictionloss")[0])
    if name == "quadratic_drag":
        damping = view.joint(where, "damping")
        return float(damping[1]) if len(damping) > 1 else 0.0
    if name == "armature":
        return float(view.joint(where, "armature")[0]) - numeric0(BACKLASH_ROTOR_PREFIX + where)
    if name == "backlash":
        if not view.has_joint(where + BACKLASH_SUFFIX):
            return 0.0
        return float(view.joint(where + BACKLASH_SUFFIX, "range")[1])
    if name == "static_friction":
        return numeric0("effect_static_friction_" + where)
    if name == "delay":
        return view.actuator(where)[1]
    if name == "deadband":
        return numeric0(f"effect_deadband_{where}")
    if name == "sensor_offset":
        return numeric0(f"effect_offset_{where}")
    if name == "sensor_deadzone":
        data = view.numeric(f"effect_deadzone_{where}")
        if data is None or len(data) < 2:
            return 0.0
        return float(data[2]) if len(data) > 2 else float(data[1] - data[0])
    raise ModelError(f"effect {name}: no reader")  # pragma: no cover


def _candidates(spec: mujoco.MjSpec, effect: Effect) -> list[str]:
    if effect.target == _ACTUATOR:
        return [a.name for a in spec.actuators if not a.name.startswith(STATIC_FRICTION_PREFIX)]
    return [
        j.name
        for j in spec.joints
        if j.type == mujoco.mjtJoint.mjJNT_HINGE and not j.name.endswith(BACKLASH_SUFFIX)
    ]


def size_scale(name: str, joint: str, source: _Source = None) -> str | None:
    """The identifiable combination an effect's size is measured against, or None if the size is
    scale-free (an angle, a time, a command). ``source`` gives the rig (None: the shipped model).

    Angle data fix torques and inertias only up to one common scale (the reference gain is a
    prior), so a torque-like size is compared as a ratio: on a joint a filtered motor drives, to the
    motor's gain "km" (the command that overcomes it; rotor inertia too); on any other joint, to
    that joint's gravity combination "g<k>" (k its 1-based place in the rig; dry friction F/g<k> is
    the sine of the angle from the bottom within which the link sticks). The shipped rig: "km" on
    theta1, "g2" on theta2."""
    unit = _effect(name).unit
    if "N m" not in unit and "kg m^2" not in unit:
        return None
    rig = _rig(source)
    if any(a.kind == "filter" for a in rig.actuators_on(joint)):
        return "km"
    return f"g{rig.joint_names.index(rig.joint(joint).name) + 1}"


def effects_present(spec: mujoco.MjSpec | mujoco.MjModel) -> list[tuple[str, str, float]]:
    """Every effect with a non-zero size: (name, joint or actuator, value), in EFFECTS order.

    Viscous damping, the nominal model's own friction model, is not an effect; the quadratic and
    other coefficients are. Accepts an MjSpec (or a compiled MjModel, for joint names it has).
    """
    if isinstance(spec, mujoco.MjModel):
        model = spec
        joints = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
        joints = [j for j in joints if j and not j.endswith(BACKLASH_SUFFIX)]
        actuators = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in range(model.nu)]
        actuators = [a for a in actuators if a and not a.startswith(STATIC_FRICTION_PREFIX)]
        names = {_JOINT: joints, _SENSOR: joints, _ACTUATOR: actuators}
    else:
        names = None
    out = []
    for effect in EFFECTS.values():
        targets = names[effect.target] if names is not None else _candidates(spec, effect)
        for where in targets:
            value = effect_value(spec, effect.name, joint=where)
            if value != 0:
                out.append((effect.name, where, value))
    return out


def command_effects(model: mujoco.MjModel, actuator: str, u: np.ndarray | float) -> np.ndarray:
    """Command as the motor sees it: the dead band ``effect_deadband_<actuator>``, if any."""
    band = _model_numeric(model, f"effect_deadband_{actuator}")
    u = np.asarray(u, dtype=float)
    if band is None or band[0] <= 0:
        return u
    return np.sign(u) * np.maximum(np.abs(u) - band[0], 0.0)


def reading_effects(model: mujoco.MjModel, joint: str, theta: np.ndarray | float) -> np.ndarray:
    """A joint sensor's reading of angle ``theta`` (rad): dead-zone clamp, then offset.

    ``effect_deadzone_<joint>`` "lo hi w" clamps the reading to lo while the wrapped angle lies in
    [lo, hi]; ``effect_offset_<joint>`` adds its value.
    """
    out = np.array(theta, dtype=float)
    zone = _model_numeric(model, f"effect_deadzone_{joint}")
    if zone is not None and zone[1] > zone[0]:
        wrapped = np.mod(out, 2 * math.pi)
        inside = (wrapped >= zone[0]) & (wrapped <= zone[1])
        out = np.where(inside, out - wrapped + zone[0], out)
    offset = _model_numeric(model, f"effect_offset_{joint}")
    if offset is not None:
        out = out + offset[0]
    return out


def has_io_effects(model: mujoco.MjModel, *, actuator: str, joints: tuple[str, ...]) -> tuple[bool, bool]:
    """Whether the model carries a command effect on ``actuator`` / reading effects on ``joints``."""
    command = _model_numeric(model, f"effect_deadband_{actuator}") is not None
    reading = any(
        _model_numeric(model, f"effect_{kind}_{joint}") is not None for kind in ("deadzone", "offset") for joint in joints
    )
    return command, reading
