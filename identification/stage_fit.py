"""One fit of an identification: its result, the fit with a progress bar, its stopping rule, and
which effects a fit of one group of experiments sizes.

Shared by the staged identification of the rotpend form (identification.staged) and the one MAP
fit of any other hinge chain (identification.rig_identify).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import mujoco

from identification.fitting import FitParameter, FitResult, fit
from identification.tables import FitTable
from twin.effects import EFFECTS, effects_present
from twin.parameters import IdentifiableParameters
from twin.progress import Progress

MAX_NFEV = 20  # Jacobian iterations per stage
FTOL = 1e-7  # relative cost change that ends a stage (identification.staged.identify)


@dataclass(frozen=True)
class StageResult:
    """One stage: its title, the train experiments it used and the fit (in stage coordinates)."""

    title: str
    experiments: tuple[str, ...]
    fit: FitResult
    identifiable: IdentifiableParameters | None  # None for a model not in the rotpend form (identify_rig)
    seconds: float
    at_bound: Mapping[str, str] = field(default_factory=dict)  # parameter -> "lower" / "upper" it ended on


def interval_of(stages: Sequence[StageResult], name: str) -> tuple[float, float] | None:
    """95% interval of ``name`` from the last of ``stages`` that fitted it with one, or None."""
    for stage in reversed(stages):
        if name in stage.fit.intervals:
            lo, hi = stage.fit.intervals[name]
            if math.isfinite(lo):
                return lo, hi
    return None


def finite(x: float) -> float | None:
    """``x``, or None (JSON null) when it is not finite."""
    return float(x) if math.isfinite(x) else None


class Finished(Protocol):
    """What every identification result (staged or a rig's MAP fit) reports about its run."""

    tables: Sequence[FitTable]
    interrupted: bool
    interrupted_at: str
    seconds: float
    steps: int


def run_fields(result: Finished) -> dict[str, object]:
    """The JSON fields every identification result shares: its fit tables, whether Ctrl-C stopped
    it and where, its wall time (s) and its simulated steps."""
    return {
        "tables": [t.as_dict() for t in result.tables],
        "interrupted": result.interrupted,
        "interrupted_at": result.interrupted_at or None,
        "seconds": result.seconds,
        "simulated_steps": result.steps,
    }


def ended_on_bound(parameters: Sequence[FitParameter], result: FitResult) -> dict[str, str]:
    """The parameters of a fit that ended on a bound (the solver projects onto them): name -> side."""
    out = {}
    for p in parameters:
        v = result.values.get(p.name)
        if v is not None and v <= p.lower:
            out[p.name] = "lower"
        elif v is not None and v >= p.upper:
            out[p.name] = "upper"
    return out


def fit_with_bar(title: str, quiet: bool, *args: object, max_nfev: int, **kw: object) -> tuple[FitResult, str]:
    """:func:`fit` with a progress bar over its iterations; the second value says where Ctrl-C
    stopped it ("" if it was not interrupted)."""
    with Progress(f"identify {' '.join(title.split()[:2])}", total=max_nfev, quiet=quiet) as bar:
        result = fit(*args, max_nfev=max_nfev, progress=lambda _k, cost: bar.update(status=f"cost {cost:.4e}"),
                     **kw)  # type: ignore[arg-type]  # fmt: skip
    where = f"{title}, after iteration {bar.count} of at most {max_nfev}" if result.interrupted else ""
    return result, where


_HELD = {"swing": "theta1", "step": "theta2"}  # the joint each stage's experiments hold still


def exercised(effect: str, joint: str, group: str) -> bool:
    """Whether stage ``group`` ("swing", "step", "free", "polish") fits the size of effect
    ``effect`` on ``joint``: where its experiments exercise it and tell it best. An effect on a held
    joint does nothing there, and the motor does not act in the free swings (theta1 held); link 2's
    effects are the swings' (below). Backlash shows only where the motor reverses (the
    unconstrained runs); in a step the link rests against one side of the gap, and a fit of the
    gap there runs to its lower bound, where the gap's derivative vanishes."""
    held = _HELD.get(group)
    if group == "free" and joint == "theta2":
        # the swings tell link 2's effects best (stage 1); in the unconstrained runs their size
        # trades against link 1's split (seen: the dry friction ran to 3.3x and the free swings'
        # error went 2x10^4x up), so they are held there (their scale following link 2's) until the polish
        return False
    if effect == "backlash":  # the motor steps push the link against one side of the gap: only reversals show it
        return group in ("free", "polish")
    if EFFECTS[effect].target == "actuator":
        return group != "swing"
    return joint != held


def effect_coordinates(spec: mujoco.MjSpec, group: str) -> list[FitParameter]:
    """A FitParameter ``effect@joint`` for the size of every effect present in ``spec`` that stage
    ``group``'s experiments exercise (bounds from the effect's typical range, see
    identification.diagnosis.candidate), starting at its current size."""
    from identification.diagnosis.candidate import effect_parameter

    return [
        effect_parameter(name, joint, value, name=f"{name}@{joint}", typical=EFFECTS[name].typical_range(joint, spec))
        for name, joint, value in effects_present(spec)
        if exercised(name, joint, group)
    ]
