"""Candidate effects: an effect of the library (twin.effects.EFFECTS) at one place of a model.

A candidate adds one parameter, its size, bounded around the plausible range the model's own rig
gives it (twin.effects.Effect.typical_range: dry friction relative to the joint's gravity torque,
armature to the inertia it sees, ...), so another rig's effects are searched at its own scale.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco

from identification.fitting import FitParameter
from twin.effects import EFFECTS, add_effect, effect_value, effects_present
from twin.errors import ModelError


@dataclass(frozen=True)
class Candidate:
    """Effect ``effect`` on joint or actuator ``joint``, with its plausible size range ``typical``
    (low, high) in the effect's unit on the model the candidate was made for."""

    effect: str
    joint: str
    typical: tuple[float, float]

    def __post_init__(self) -> None:
        if self.effect not in EFFECTS:
            raise ModelError(f"candidate: unknown effect {self.effect!r}: known are {', '.join(EFFECTS)}")
        lo, hi = self.typical
        if not (0 < lo < hi and math.isfinite(hi)):
            raise ModelError(f"candidate {self.label}: typical range {self.typical!r} must be 0 < low < high")

    @classmethod
    def on(cls, spec: mujoco.MjSpec, effect: str, joint: str) -> Candidate:
        """The candidate ``effect`` on ``joint`` with the range ``spec``'s rig gives it."""
        if effect not in EFFECTS:
            raise ModelError(f"unknown effect {effect!r}: known are {', '.join(EFFECTS)}")
        return cls(effect, joint, EFFECTS[effect].typical_range(joint, spec))

    @property
    def label(self) -> str:
        return f"{self.effect}@{self.joint}"

    @property
    def unit(self) -> str:
        return EFFECTS[self.effect].unit

    @property
    def signed(self) -> bool:
        """Whether the size takes either sign (a sensor offset); the typical range is of |size|."""
        return EFFECTS[self.effect].signed

    def negligible_below(self, share: float) -> float:
        """The size below which the effect is negligible: ``share`` of the low end of its range."""
        return share * self.typical[0]


def _nested_with_present(spec: mujoco.MjSpec, effect: str, joint: str) -> bool:
    """Whether an effect that contains ``effect`` or is contained in it (static and dry friction)
    is on ``joint`` already: the joint has its Coulomb level, a second one is not a candidate."""
    card = EFFECTS[effect]
    return any(j == joint and (EFFECTS[n].generalizes == effect or card.generalizes == n)
               for n, j, _ in effects_present(spec))  # fmt: skip


def candidates_for(spec: mujoco.MjSpec, *, effects: Sequence[str] | None = None) -> list[Candidate]:
    """Every (effect, place) of the library that ``spec`` allows and does not have yet.

    ``effects`` restricts the effect names (each must be in the library); places come from each
    effect's list on ``spec``'s rig (twin.effects.Effect.joints_on).
    """
    names = list(EFFECTS) if effects is None else list(effects)
    unknown = [n for n in names if n not in EFFECTS]
    if unknown:
        raise ModelError(f"unknown effect {unknown[0]!r}: known are {', '.join(EFFECTS)}")
    out = []
    for name in names:
        for where in EFFECTS[name].joints_on(spec):
            if effect_value(spec, name, joint=where) != 0 or _nested_with_present(spec, name, where):
                continue
            out.append(Candidate.on(spec, name, where))
    return out


def parse_effects(text: str | None) -> list[str] | None:
    """The effect names of a comma-separated ``--effects`` option (None: the whole library)."""
    if not text:
        return None
    from twin.errors import OptionError

    names = [e.strip() for e in text.split(",") if e.strip()]
    unknown = [n for n in names if n not in EFFECTS]
    if unknown or not names:
        raise OptionError(f"--effects {text!r}: unknown effect {unknown[0] if unknown else '(none given)'!r}; "
                          f"known are {', '.join(EFFECTS)}")  # fmt: skip
    return names


def effect_parameter(
    effect: str, joint: str, start: float, *, typical: tuple[float, float], name: str | None = None
) -> FitParameter:
    """The size of ``effect`` on ``joint`` as a fit parameter named ``name`` (default
    ``effect@joint``), bounded around its plausible range ``typical``: [low / 20, 10 high], or
    +-10 high for a signed effect (a sensor offset). A positive effect's lower bound stays above 0:
    size 0 removes the effect, which changes the model's structure."""
    card = EFFECTS[effect]
    lo, hi = typical
    apply = _applier(effect, joint)
    lower, upper = (-10.0 * hi, 10.0 * hi) if card.signed else (lo / 20.0, 10.0 * hi)
    return FitParameter(
        name=name or f"{effect}@{joint}",
        value=min(max(float(start), lower), upper),
        lower=lower,
        upper=upper,
        scale=hi if card.signed else math.sqrt(lo * hi),
        unit=card.unit,
        apply=apply,
    )


def _applier(effect: str, joint: str):
    def apply(spec: mujoco.MjSpec, value: float) -> None:
        add_effect(spec, effect, value, joint=joint)

    apply.__name__ = f"apply_{effect}_{joint}"
    return apply


def shape_parameter(spec: mujoco.MjSpec, label: str) -> FitParameter:
    """The shape ``label`` ("effect.name@joint", twin.shapes) of ``spec`` as a fit parameter
    bounded by what ``spec`` can simulate (twin.shapes.shape_range), starting at its value. A trial
    outside what the trial's own model can simulate (a fitted damping that moved the RK4 bound) is
    an infeasible point of the fit."""
    from twin.shapes import shape_range, shape_value

    shape, joint = parse_shape(label)
    lo, hi = shape_range(spec, shape, joint=joint)
    return FitParameter(name=label, value=min(max(shape_value(spec, shape, joint=joint), lo), hi), lower=lo,
                        upper=hi, scale=math.sqrt(lo * hi), unit=shape.unit, apply=_shape_applier(label))  # fmt: skip


def parse_shape(label: str):
    """(twin.shapes.Shape, joint) of a label "effect.name@joint"; ModelError naming it otherwise."""
    from twin.shapes import shape_of

    head, sep, joint = label.partition("@")
    effect, dot, name = head.partition(".")
    if not (sep and dot and joint):
        raise ModelError(f"shape {label!r}: expected EFFECT.NAME@JOINT")
    return shape_of(effect, name), joint


def _shape_applier(label: str):
    from twin.errors import ParameterError
    from twin.shapes import set_shape

    shape, joint = parse_shape(label)

    def apply(spec: mujoco.MjSpec, value: float) -> None:
        try:
            set_shape(spec, shape, value, joint=joint)
        except ModelError as err:
            raise ParameterError(str(err)) from None

    apply.__name__ = f"apply_{shape.effect}_{shape.name}_{joint}"
    return apply
