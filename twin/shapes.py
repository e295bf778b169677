"""Shape parameters of the library's effects: what an effect's size alone does not fix.

An effect of twin.effects has one size; its shape is fixed by the library unless a refit frees it.
The one shape a rig commonly does not share:

- backlash ``rotor`` (kg m^2): the inertia on the motor side of the play (the driven hinge's
  ``armature``; the rest of the drive's inertia is the link's body). twin.effects gives the rotor
  the largest of a quarter of the body's axis inertia and the least inertia that RK4 at the model's
  timestep keeps stable under the joint's damping b (b h / r <= 2); a drive whose inertia sits
  mostly on the link side has a lighter rotor. :func:`set_shape` moves inertia between rotor and
  body at a constant total, so with the gap closed the dynamics do not change.

A rotor lighter than b h / 2 needs a smaller timestep: :func:`timestep_for` gives the timestep
that simulates it, :func:`with_timestep` sets it (every effect whose MJCF depends on the timestep
rewritten). RK4's real-axis stability limit for the rotor's damping pole is b h / r = 2.785; the
bound keeps the margin of twin.effects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from twin.effects import (
    _RK4_MARGIN,
    BACKLASH_ROTOR_PREFIX,
    _axis_inertia,
    _hinge,
    _numeric_spec,
    _set_numeric,
    _triangle,
    add_effect,
    effect_value,
    effects_present,
)
from twin.errors import ModelError

LINK_SHARE_MIN = 0.1
"""The least share of the drive's axis inertia left on the link's body when the rotor is set: a
body needs an inertia of its own, and a rotor above 90% of the drive is outside what a backlash
between a motor and a link means (twin.effects refuses the same)."""


@dataclass(frozen=True)
class Shape:
    """One shape parameter of an effect: ``effect``, ``name``, ``unit`` and what it means."""

    effect: str
    name: str
    unit: str
    meaning: str

    def label(self, joint: str) -> str:
        return f"{self.effect}.{self.name}@{joint}"


SHAPES: dict[str, tuple[Shape, ...]] = {
    "backlash": (Shape("backlash", "rotor", "kg m^2", "inertia on the motor side of the play"),),
}


def shape_of(effect: str, name: str) -> Shape:
    for s in SHAPES.get(effect, ()):
        if s.name == name:
            return s
    known = ", ".join(s.label("<joint>") for ss in SHAPES.values() for s in ss)
    raise ModelError(f"shape {effect}.{name}: unknown; known are {known}")


def shapes_present(spec: mujoco.MjSpec) -> list[tuple[Shape, str, float]]:
    """(shape, place, value) of every shape of the effects present in ``spec``."""
    return [(s, joint, shape_value(spec, s, joint=joint))
            for name, joint, _ in effects_present(spec) for s in SHAPES.get(name, ())]  # fmt: skip


def _rotor_joint(spec: mujoco.MjSpec, joint: str) -> mujoco.MjsJoint:
    if effect_value(spec, "backlash", joint=joint) == 0:
        raise ModelError(f"shape backlash.rotor@{joint}: the model has no backlash on {joint!r}")
    return _hinge(spec, joint, "backlash")


def shape_value(spec: mujoco.MjSpec, shape: Shape, *, joint: str) -> float:
    """The current value of ``shape`` on ``joint`` (its unit)."""
    _rotor_joint(spec, joint)
    return float(_numeric_spec(spec, BACKLASH_ROTOR_PREFIX + joint).data[0])


def _drive_inertia(spec: mujoco.MjSpec, joint: str) -> tuple[mujoco.MjsBody, int, float]:
    """The driven hinge's body, the index of its axis moment, and the drive's axis inertia
    (the body's moment plus the rotor)."""
    hinge = _rotor_joint(spec, joint)
    body = hinge.parent
    index = _axis_inertia(body, np.asarray(hinge.axis, dtype=float), "backlash")
    return body, index, float(body.inertia[index]) + shape_value(spec, shape_of("backlash", "rotor"), joint=joint)


def shape_range(spec: mujoco.MjSpec, shape: Shape, *, joint: str) -> tuple[float, float]:
    """The values ``spec`` can simulate (low, high): from the least rotor RK4 keeps stable at the
    model's timestep under the joint's damping (b h / 2; at least 1% of the drive) to
    1 - :data:`LINK_SHARE_MIN` of the drive's axis inertia."""
    hinge = _rotor_joint(spec, joint)
    _, _, total = _drive_inertia(spec, joint)
    lo = max(float(hinge.damping[0]) * float(spec.option.timestep) / _RK4_MARGIN, 0.01 * total)
    return lo, (1.0 - LINK_SHARE_MIN) * total


def timestep_for(spec: mujoco.MjSpec, shape: Shape, value: float, *, joint: str) -> float:
    """The largest timestep h / k (k = 1, 2, 3, ...: it still divides the sample period) at which
    ``value`` is inside :func:`shape_range`."""
    hinge = _rotor_joint(spec, joint)
    h = float(spec.option.timestep)
    b = float(hinge.damping[0])
    if value <= 0 or not math.isfinite(value):
        raise ModelError(f"shape {shape.label(joint)} = {value!r}: must be a positive number ({shape.unit})")
    k = max(1, math.ceil(b * h / (_RK4_MARGIN * value) - 1e-12))
    return h / k


def with_timestep(spec: mujoco.MjSpec, timestep: float) -> None:
    """Set ``spec``'s timestep in place, with the MJCF of every effect that depends on it rewritten
    (a delay's ring buffer of samples; a backlash's limit keeps its time constant 4 of the timesteps
    it was made for, which stays at least 2 of any smaller one)."""
    if not 0 < timestep <= float(spec.option.timestep):
        raise ModelError(f"timestep {timestep!r}: must be > 0 and at most the model's {spec.option.timestep}")
    spec.option.timestep = float(timestep)
    for name, joint, value in effects_present(spec):
        if name == "delay":
            add_effect(spec, name, value, joint=joint)


def set_shape(spec: mujoco.MjSpec, shape: Shape, value: float, *, joint: str) -> None:
    """Set ``shape`` on ``joint`` to ``value`` in place. The backlash rotor takes its inertia from
    the link's body (or gives it back): the drive's total is kept. ModelError outside
    :func:`shape_range` (a rotor too light for the timestep names the one it needs)."""
    body, index, total = _drive_inertia(spec, joint)
    lo, hi = shape_range(spec, shape, joint=joint)
    if not lo * (1 - 1e-9) <= value <= hi * (1 + 1e-9):
        need = f"; it needs a timestep of {timestep_for(spec, shape, value, joint=joint):.4g} s" if 0 < value < lo else ""
        raise ModelError(f"shape {shape.label(joint)} = {value!r} {shape.unit}: outside [{lo:.4g}, {hi:.4g}] "
                         f"at the model's timestep {spec.option.timestep} s{need}")  # fmt: skip
    hinge = _hinge(spec, joint, "backlash")
    old = shape_value(spec, shape, joint=joint)
    inertia = list(body.inertia)
    inertia[index] = total - value
    body.inertia = _triangle(inertia, index)
    hinge.armature = float(hinge.armature) - old + value
    _set_numeric(spec, BACKLASH_ROTOR_PREFIX + joint, [float(value)])


def copy_shapes(source: mujoco.MjSpec, spec: mujoco.MjSpec) -> None:
    """Give ``spec`` (in place) ``source``'s timestep where that is finer and every shape of
    ``source`` whose effect ``spec`` has, each within what ``spec`` can simulate."""
    if float(source.option.timestep) < float(spec.option.timestep):
        with_timestep(spec, float(source.option.timestep))
    for shape, joint, value in shapes_present(source):
        if effect_value(spec, shape.effect, joint=joint) != 0:
            lo, hi = shape_range(spec, shape, joint=joint)
            set_shape(spec, shape, min(max(value, lo), hi), joint=joint)
