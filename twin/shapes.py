"""Shape parameters of the library's effects: what an effect's size alone does not fix.

An effect of twin.effects has one size; its shape is fixed by the library unless a refit frees it.
The shapes a rig commonly does not share:

- backlash ``rotor`` (kg m^2): the inertia on the motor side of the play (the driven hinge's
  ``armature``; the rest of the drive's inertia is the link's body). twin.effects gives the rotor
  the largest of a quarter of the body's axis inertia and the least inertia that RK4 at the model's
  timestep keeps stable under the joint's damping b (b h / r <= 2); a drive whose inertia sits
  mostly on the link side has a lighter rotor. :func:`set_shape` moves inertia between rotor and
  body at a constant total, so with the gap closed the dynamics do not change.
- static friction ``stribeck`` (rad/s): the speed over which LuGre's friction falls from the
  breakaway level to the Coulomb level (the library's 0.1 rad/s).
- static friction ``deflection`` (rad): the bristles' pre-sliding deflection at breakaway, which
  sets their stiffness Fs / deflection (the library's 0.02 rad).

A shape whose range starts at what the integrator can simulate (``finer``: a rotor lighter than
b h / 2, bristles stiffer than :data:`DEFLECTION_PER_STEP` h allows) needs a smaller timestep
below it: :func:`timestep_for` gives the timestep that simulates a value, :func:`with_timestep`
sets it (every effect whose MJCF depends on the timestep rewritten). RK4's real-axis stability
limit for the rotor's damping pole is b h / r = 2.785; the bound keeps the margin of twin.effects.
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
    set_static_friction_shape,
    static_friction_shape,
)
from twin.errors import ModelError

LINK_SHARE_MIN = 0.1
"""The least share of the drive's axis inertia left on the link's body when the rotor is set: a
body needs an inertia of its own, and a rotor above 90% of the drive is outside what a backlash
between a motor and a link means (twin.effects refuses the same)."""


STRIBECK_RANGE = (0.01, 1.0)
"""rad/s: a Stribeck velocity below 0.01 rad/s drops the friction within a speed the 5 ms samples
of a 12-bit angle resolve only over a tenth of a second (one count, 1.5e-3 rad, per 0.15 s), as
long as a sticking episode lasts; above 1 rad/s the friction stays at breakaway over the swings of
a rig like this (peak speeds of a few rad/s), which is Coulomb friction at the breakaway level,
the nested dry friction."""

DEFLECTION_PER_STEP = 8.0
"""rad/s: the least bristle deflection at breakaway RK4 simulates at timestep h is 8 h. The bristle
state relaxes at up to 2 |v| / deflection (LuGre with the Coulomb level at half the breakaway), and
RK4 keeps that stable for a rate times h below 2.785; 8 h holds it at link speeds up to 11 rad/s,
the library's 0.02 rad at the twin's 2.5 ms."""

DEFLECTION_MAX = 0.2
"""rad: a pre-sliding deflection above 0.2 rad (11 degrees of spring-back at every sticking) is no
longer friction's bristles but a compliance of the drive, which backlash and the link's own
parameters describe."""


@dataclass(frozen=True)
class Shape:
    """One shape parameter of an effect: ``effect``, ``name``, ``unit`` and what it means;
    ``finer``: its range's low end is the least the model's integrator simulates at its timestep
    (:func:`timestep_for` gives the finer timestep a smaller value needs)."""

    effect: str
    name: str
    unit: str
    meaning: str
    finer: bool = False

    def label(self, joint: str) -> str:
        return f"{self.effect}.{self.name}@{joint}"


SHAPES: dict[str, tuple[Shape, ...]] = {
    "backlash": (Shape("backlash", "rotor", "kg m^2", "inertia on the motor side of the play", finer=True),),
    "static_friction": (
        Shape("static_friction", "stribeck", "rad/s", "speed over which the friction falls from breakaway to Coulomb"),
        Shape("static_friction", "deflection", "rad", "bristle deflection at breakaway (stiffness Fs / deflection)",
              finer=True),
    ),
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


def _present(spec: mujoco.MjSpec, shape: Shape, joint: str) -> None:
    if effect_value(spec, shape.effect, joint=joint) == 0:
        raise ModelError(f"shape {shape.label(joint)}: the model has no {shape.effect} on {joint!r}")


def shape_value(spec: mujoco.MjSpec, shape: Shape, *, joint: str) -> float:
    """The current value of ``shape`` on ``joint`` (its unit)."""
    _present(spec, shape, joint)
    if shape.effect == "backlash":
        return float(_numeric_spec(spec, BACKLASH_ROTOR_PREFIX + joint).data[0])
    stribeck, deflection = static_friction_shape(spec, joint)
    return stribeck if shape.name == "stribeck" else deflection


def _drive_inertia(spec: mujoco.MjSpec, joint: str) -> tuple[mujoco.MjsBody, int, float]:
    """The driven hinge's body, the index of its axis moment, and the drive's axis inertia
    (the body's moment plus the rotor)."""
    hinge = _hinge(spec, joint, "backlash")
    body = hinge.parent
    index = _axis_inertia(body, np.asarray(hinge.axis, dtype=float), "backlash")
    return body, index, float(body.inertia[index]) + shape_value(spec, shape_of("backlash", "rotor"), joint=joint)


def _least(spec: mujoco.MjSpec, shape: Shape, joint: str, timestep: float) -> float:
    """The least value of a ``finer`` shape the integrator simulates at ``timestep`` (proportional to it)."""
    if shape.effect == "backlash":
        return float(_hinge(spec, joint, "backlash").damping[0]) * timestep / _RK4_MARGIN
    return DEFLECTION_PER_STEP * timestep


def shape_range(spec: mujoco.MjSpec, shape: Shape, *, joint: str) -> tuple[float, float]:
    """The values ``spec`` can simulate (low, high). The rotor: from the least RK4 keeps stable at
    the model's timestep under the joint's damping (b h / 2; at least 1% of the drive) to
    1 - :data:`LINK_SHARE_MIN` of the drive's axis inertia; the Stribeck velocity
    :data:`STRIBECK_RANGE`; the deflection from :data:`DEFLECTION_PER_STEP` h to :data:`DEFLECTION_MAX`."""
    _present(spec, shape, joint)
    h = float(spec.option.timestep)
    if shape.effect == "backlash":
        _, _, total = _drive_inertia(spec, joint)
        return max(_least(spec, shape, joint, h), 0.01 * total), (1.0 - LINK_SHARE_MIN) * total
    if shape.name == "stribeck":
        return STRIBECK_RANGE
    return _least(spec, shape, joint, h), DEFLECTION_MAX


def timestep_for(spec: mujoco.MjSpec, shape: Shape, value: float, *, joint: str) -> float:
    """The largest timestep h / k (k = 1, 2, 3, ...: it still divides the sample period) at which
    ``value`` is inside :func:`shape_range` (the model's own for a shape not ``finer``)."""
    _present(spec, shape, joint)
    h = float(spec.option.timestep)
    if value <= 0 or not math.isfinite(value):
        raise ModelError(f"shape {shape.label(joint)} = {value!r}: must be a positive number ({shape.unit})")
    if not shape.finer:
        return h
    k = max(1, math.ceil(_least(spec, shape, joint, h) / value - 1e-12))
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
    the link's body (or gives it back): the drive's total is kept; the static friction's shape
    keeps its breakaway. ModelError outside :func:`shape_range` (a value below what the timestep
    simulates names the timestep it needs)."""
    lo, hi = shape_range(spec, shape, joint=joint)
    if not lo * (1 - 1e-9) <= value <= hi * (1 + 1e-9):
        need = f"; it needs a timestep of {timestep_for(spec, shape, value, joint=joint):.4g} s" if shape.finer and 0 < value < lo else ""
        raise ModelError(f"shape {shape.label(joint)} = {value!r} {shape.unit}: outside [{lo:.4g}, {hi:.4g}] "
                         f"at the model's timestep {spec.option.timestep} s{need}")  # fmt: skip
    if shape.effect == "static_friction":
        stribeck, deflection = static_friction_shape(spec, joint)
        values = {"stribeck": stribeck, "deflection": deflection, shape.name: float(value)}
        set_static_friction_shape(spec, joint, stribeck=values["stribeck"], deflection=values["deflection"])
        return
    body, index, total = _drive_inertia(spec, joint)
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
