"""The shape step of ``improve``: an accepted effect's shape parameters, fitted when the data tell them.

An effect of the library has a size and a shape the library fixes (twin.shapes: a backlash's rotor
inertia, a static friction's Stribeck velocity and bristle deflection). After an effect is accepted and everything refitted, each of its shapes is freed in a
refit and kept when the same likelihood-ratio test as every decision passes (one parameter more,
identification.diagnosis.select) against the refit with the shape held, from the same start with
the same budget: a refit is not at its optimum after its few polish iterations, and a comparison
with the model it started from would credit the shape with the iterations. A shape that the fit
drives to the least value the model's integrator can simulate (a rotor too light for RK4 at the
model's timestep, the library's rotor being that least value, so a lighter one shows only there;
bristles too stiff for it) is
refitted at the next finer timestep, h / 2, h / 3, ... down to the model's own over
:data:`FINEST`, each kept when it passes the test against the best kept so far: the integrator
the shape needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco

from identification.diagnosis.candidate import parse_shape
from identification.diagnosis.executor import Executor
from identification.diagnosis.refit import Data, Refit, RefitTask, best_of, estimators, run_refits
from identification.diagnosis.select import critical, lr_statistic
from identification.rig_parameters import PriorWidths
from twin.parameters import to_xml
from twin.shapes import SHAPES, shape_range, with_timestep

FINEST = 4
"""The finest timestep a shape step tries is the model's over FINEST: each division multiplies
every later simulation's cost by as much, and a rotor needing a step finer than that (under a
quarter of the least RK4 allows at the model's own step) is below the inertia of any motor's
shaft and coupling on a drive of this size; the fit then ends on that bound and says so."""

AT_BOUND = 1.02
"""A shape within 2 % of its lower bound is on it: a bounded least-squares step that wants to go
below the bound ends on it, and the refit's own resolution of a size is about that
(identification.diagnosis.refit.LINE_EVALUATIONS: +-2 %)."""


@dataclass(frozen=True)
class ShapeFit:
    """One shape's step: its ``label`` ("effect.name@joint"), the value of the refit kept (or,
    when none passed, of the first free one) and its LR against the best before it, whether the
    test ``kept`` it, the model ``timestep`` it was fitted at, and whether it ended ``on_bound``
    (the least that timestep can simulate)."""

    label: str
    value: float
    statistic: float
    kept: bool
    timestep: float
    on_bound: bool


def _refits(model: Refit, starts: list[tuple[str | None, mujoco.MjSpec]], data: Data, *, reference_xml: str,
            priors: PriorWidths | None, max_nfev: int, executor: Executor, stated_priors: bool) -> list[Refit]:  # fmt: skip
    """``model``'s refit from each start (a shape label to free, or None to hold every shape; the
    start model, ``model``'s structure at some timestep), every window from ``model``'s states."""
    tasks, per = [], []
    for label, spec in starts:
        ests = estimators(spec, stated_priors=stated_priors)
        tasks += [RefitTask(to_xml(spec), data, reference_xml, priors, max_nfev, e, stated_priors, initial=model.initial,
                            keep_jacobian=True, shapes=(label,) if label else (),
                            start=f"{label or 'shapes held'} at h {float(spec.option.timestep) * 1e3:.4g} ms, {e.value}")
                  for e in ests]  # fmt: skip
        per.append(len(ests))
    done = run_refits(executor, tasks)
    out, at = [], 0
    for n in per:
        out.append(best_of(done[at : at + n]))
        at += n
    return out


def _on_bound(fitted: Refit, label: str) -> bool:
    """Whether a ``finer`` shape (twin.shapes.Shape) ended on the least its timestep simulates."""
    shape, joint = parse_shape(label)
    if not shape.finer:
        return False
    lo, _ = shape_range(fitted.spec, shape, joint=joint)
    return dict(fitted.shapes)[label] <= AT_BOUND * lo


def _fit_of(refit: Refit, label: str, statistic: float, kept: bool) -> ShapeFit:
    return ShapeFit(label, dict(refit.shapes)[label], statistic, kept, refit.timestep, _on_bound(refit, label))


def shape_step(joint: Refit, effect: tuple[str, str], data: Data, *, reference: mujoco.MjSpec,
               priors: PriorWidths | None, max_nfev: int, executor: Executor,
               stated_priors: bool) -> tuple[Refit, tuple[ShapeFit, ...]]:  # fmt: skip
    """The shapes of ``effect`` (name, place) in ``joint`` refitted (module doc): the model kept
    and each shape's :class:`ShapeFit`. Every refit starts from ``joint`` with the same budget:
    the shape held, the shape free at the model's timestep and, while the free shape ends on the
    least its timestep can simulate, free at the next finer one. Each is kept when it passes the
    test against the best kept so far (at first the held refit, the same structure as ``joint``;
    the lower-cost of the two is what a shape the test does not need leaves)."""
    opts = {"reference_xml": to_xml(reference), "priors": priors, "max_nfev": max_nfev, "executor": executor,
            "stated_priors": stated_priors}  # fmt: skip
    h0, fits = joint.timestep, []
    for shape in SHAPES.get(effect[0], ()):
        label = shape.label(effect[1])
        held, free = _refits(joint, [(None, joint.spec), (label, joint.spec)], data, **opts)
        best, fit, k = best_of([joint, held]), None, 1
        while True:
            lr = lr_statistic(best.train, best.prior_cost, free.train, free.prior_cost)
            if lr > critical(1):
                best, fit = free, _fit_of(free, label, lr, True)
            elif fit is None:
                fit = _fit_of(free, label, lr, False)
            if not _on_bound(free, label) or k >= FINEST:
                break
            k += 1
            spec = joint.spec
            with_timestep(spec, h0 / k)
            free = _refits(joint, [(label, spec)], data, **opts)[0]
        fits.append(fit)
        joint = best
    return joint, tuple(fits)
