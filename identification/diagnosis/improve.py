"""``improve``: diagnose, add the missing effect, refit everything, and again, until nothing is missing.

Each round is a diagnosis (identification.diagnosis.search). When it names a missing effect:

1. joint refit: every parameter and every effect found so far, from two starts (the accepted
   candidate's refit, and the reference model's values with each effect's size searched within a
   factor 2 of its refitted one); the lower MAP cost is kept. The first start continues the
   accepted refit from its end, as a diagnosis alone polishes it (identification.diagnosis.search,
   step 5), so the round's search leaves that polish out: the sizes improve reports are the joint
   refit's. A greedy addition from a biased fit leaves the earlier effects and the
   parameters where the missing one had pushed them; refitting them all together undoes that.
2. backward step: every earlier effect is tested again by the same likelihood-ratio test, now that
   the later ones are in, and dropped if the model without it is as good; and every effect that
   contains a simpler one on its place (static friction contains dry friction) is tested against
   that simpler one again, the simpler one kept unless the test prefers the general (the choice
   between them was made on a refit that the joint refit has since moved).
   Then, when asked for (``shapes``), the shape step: the accepted effect's shape parameters (a
   backlash's rotor inertia) freed and kept by the same test, at a finer timestep when the shape
   needs one (identification.diagnosis.shape_step).
3. the refitted model is written to ``out/model_<k>_<effect>.xml`` and is the next round's model
   under test, its joint refit the next round's null. The joint refit, the backward step and the
   next round run on the windows of the runs chaotic on the accepted refit and of the undriven ones
   (which runs are chaotic depends on the structure: a backlash makes more of them so; the joint refit has that structure
   and differs from the accepted refit by a refit's step, which can tip a run near the line).

The rounds end at a decision other than ``effect_missing`` or after ``max_effects`` effects. A last
round that decides ``parameters_off`` (its refit of the model's own structure beats the model under
test on the held-out runs) writes that refit, ``out/model_<k>_parameters.xml``, as the final model.
Ctrl-C keeps every finished round's model and returns what is done (``Improvement.interrupted``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import mujoco

from identification.diagnosis.candidate import Candidate
from identification.diagnosis.executor import Executor, LocalExecutor
from identification.diagnosis.refit import (
    Data,
    Refit,
    RefitTask,
    best_of,
    best_per,
    estimators,
    run_refits,
    tested,
)
from identification.diagnosis.search import Search, diagnosis_data, search
from identification.diagnosis.select import Decision, Reason, critical, floor_band, lr_statistic
from identification.diagnosis.shape_step import ShapeFit, shape_step
from identification.experiments import Experiment
from identification.rig_parameters import DEFAULT_PRIORS, PriorWidths
from twin.effects import EFFECTS, add_effect
from twin.parameters import save_model, to_xml
from twin.progress import Stopwatch, say, summed
from twin.reproducible import on_one_blas_thread
from twin.shapes import copy_shapes


@dataclass(frozen=True)
class Round:
    """One round: its ``search``, the joint refit after an accepted effect (or the refit of the
    model's own structure that a ``parameters_off`` decision keeps; None otherwise), the effects
    the backward step removed, the general effects it replaced by the simpler ones they contain
    (general, simpler, place), the model written (None when nothing was written), the accepted
    effect's shape step (identification.diagnosis.shape_step) and the wall seconds of the steps
    after the search (``phases``: name -> seconds)."""

    index: int
    search: Search = field(repr=False)
    joint: Refit | None = field(default=None, repr=False)
    removed: tuple[tuple[str, str], ...] = ()
    model: Path | None = None
    shapes: tuple[ShapeFit, ...] = ()
    simplified: tuple[tuple[str, str, str], ...] = ()
    phases: dict[str, float] = field(default_factory=dict)

    @property
    def phase_seconds(self) -> dict[str, float]:
        """The round's wall seconds by phase: its search's (identification.diagnosis.search.Search.phases),
        then the steps after an accepted effect."""
        return {**self.search.phases, **self.phases}

    @property
    def decision(self) -> Decision:
        """The search's decision, its effect's size, interval and held-out residual those of the
        joint refit (the model written) when the round kept the accepted effect: the test decides
        on the candidate's refit, which stops on its iteration budget; the joint refit continues it
        (module doc, step 1). As the search's otherwise."""
        d = self.search.decision
        if self.joint is None or not d.missing or self.kept != (d.effect, d.joint) or self.joint.test is None:
            return d
        size = dict(((n, j), v) for n, j, v in self.joint.effects)[self.kept]
        return replace(d, size=size, interval=self.joint.effect_interval(*self.kept),
                       after_mse=self.joint.test.median_mse, after_band=floor_band(self.joint.test))  # fmt: skip

    @property
    def kept(self) -> tuple[str, str] | None:
        """The effect this round added (effect, place) as the model keeps it: the accepted one, or
        the simpler one the backward step replaced it by; None when the round added none."""
        d = self.search.decision
        if self.joint is None or not d.missing:
            return None
        return kept_effect((d.effect, d.joint), self.simplified)  # type: ignore[arg-type]


def kept_effect(added: tuple[str, str], simplified: Sequence[tuple[str, str, str]]) -> tuple[str, str]:
    """``added`` (effect, place), or the simpler effect a (general, simpler, place) of
    ``simplified`` replaced it by."""
    return next(((n, j) for g, n, j in simplified if (g, j) == added), added)


@dataclass(frozen=True)
class Improvement:
    """Every finished round, the final model (the last round's model, or the input's path), and
    whether Ctrl-C stopped it."""

    rounds: tuple[Round, ...]
    final: Path | None
    interrupted: bool = False
    seconds: float = 0.0

    @property
    def phases(self) -> dict[str, float]:
        """Wall seconds by phase summed over the rounds (:attr:`Round.phase_seconds`)."""
        return summed(r.phase_seconds for r in self.rounds)

    @property
    def effects(self) -> tuple[tuple[str, str, float], ...]:
        """The effects of the final model (effect, place, size)."""
        for r in reversed(self.rounds):
            if r.joint is not None:
                return r.joint.effects
        return self.rounds[0].search.null.effects if self.rounds else ()


def _from_reference(reference: mujoco.MjSpec, fitted: Refit) -> mujoco.MjSpec:
    out = reference.copy()
    for name, joint, value in fitted.effects:
        add_effect(out, name, value, joint=joint)
    copy_shapes(fitted.spec, out)
    return out


def joint_refit(accepted: Refit, data: Data, *, reference: mujoco.MjSpec, priors: PriorWidths | None,
                max_nfev: int, executor: Executor, stated_priors: bool, same_windows: bool = True) -> Refit:  # fmt: skip
    """The accepted model refitted on ``data`` from two starts (module doc, step 1) by each
    estimator (identification.diagnosis.refit.estimators); the lower MAP cost. ``same_windows``:
    ``data`` has the windows the accepted refit was fitted on, so its states start them."""
    ref_xml = to_xml(reference)
    search = tuple((n, j, v / 2.0, 2.0 * v) for n, j, v in accepted.effects)
    starts = [(accepted.xml, "the accepted refit", accepted.initial if same_windows else None, ()),
              (to_xml(_from_reference(reference, accepted)), "the reference values", None, search)]  # fmt: skip
    tasks = [RefitTask(xml, data, ref_xml, priors, max_nfev, e, stated_priors, initial=initial, search=lines,
                       keep_jacobian=True, start=f"{label}, {e.value}")
             for xml, label, initial, lines in starts for e in estimators(accepted.spec, stated_priors=stated_priors)]  # fmt: skip
    return best_of(run_refits(executor, tasks))


def backward(joint: Refit, keep: tuple[str, str], data: Data, *, reference: mujoco.MjSpec,
             priors: PriorWidths | None, max_nfev: int, executor: Executor,
             stated_priors: bool) -> tuple[Refit, tuple[tuple[str, str], ...]]:  # fmt: skip
    """Drop each earlier effect (all but ``keep``) that the test no longer needs (module doc, step 2)."""
    earlier = [(n, j) for n, j, _ in joint.effects if (n, j) != keep]
    if not earlier:
        return joint, ()
    ref_xml = to_xml(reference)
    ests = estimators(joint.spec, stated_priors=stated_priors)
    tasks = []
    for name, place in earlier:
        spec = joint.spec
        add_effect(spec, name, 0.0, joint=place)
        tasks += [RefitTask(to_xml(spec), data, ref_xml, priors, max_nfev, e, stated_priors, initial=joint.initial,
                            keep_jacobian=True, start=f"without {name}@{place}, {e.value}") for e in ests]  # fmt: skip
    done = run_refits(executor, tasks)
    without = best_per(done, len(ests))
    # the effect whose removal costs least; dropped if the test does not need it
    lr, weakest, dropped = min(((lr_statistic(r.train, r.prior_cost, joint.train, joint.prior_cost), r, e)
                                for r, e in zip(without, earlier, strict=True)), key=lambda t: (t[0], t[2]))  # fmt: skip
    return (weakest, (dropped,)) if lr <= critical(1) else (joint, ())


def simplified(joint: Refit, data: Data, *, reference: mujoco.MjSpec, priors: PriorWidths | None, max_nfev: int,
               executor: Executor, stated_priors: bool) -> tuple[Refit, tuple[tuple[str, str, str], ...]]:  # fmt: skip
    """Each effect of ``joint`` that contains a simpler one on its place, replaced by that one when
    the test does not prefer the general (module doc, step 2): the simpler one refitted from
    ``joint`` without the general, its size searched from the general's; the replacement of least
    LR is made if that LR is within the level."""
    present = {(n, j) for n, j, _ in joint.effects}
    general = [(n, j, v) for n, j, v in joint.effects
               if EFFECTS[n].generalizes and (EFFECTS[n].generalizes, j) not in present]  # fmt: skip
    if not general:
        return joint, ()
    ref_xml = to_xml(reference)
    ests = estimators(joint.spec, stated_priors=stated_priors)
    tasks = []
    for name, place, value in general:
        spec = joint.spec
        add_effect(spec, name, 0.0, joint=place)
        simpler = Candidate.on(spec, EFFECTS[name].generalizes, place)
        tasks += [RefitTask(to_xml(spec), data, ref_xml, priors, max_nfev, e, stated_priors, added=simpler, size=value,
                            initial=joint.initial, keep_jacobian=True, start=f"{simpler.label} for {name}, {e.value}")
                  for e in ests]  # fmt: skip
    refits = best_per(run_refits(executor, tasks), len(ests))
    lr, best, (name, place, _) = min(((lr_statistic(r.train, r.prior_cost, joint.train, joint.prior_cost), r, g)
                                      for r, g in zip(refits, general, strict=True)), key=lambda t: (t[0], t[2]))  # fmt: skip
    if lr > critical(1):
        return joint, ()
    return best, ((name, EFFECTS[name].generalizes, place),)


def _last_round(k: int, s: Search, out: Path) -> Round:
    """The round that ends the rounds: with the test's null written as ``model_<k>_parameters.xml``
    when the decision is ``parameters_off`` (module doc)."""
    if s.decision.reason is not Reason.PARAMETERS_OFF:
        return Round(k, s)
    return Round(k, s, s.null, model=save_model(s.null.spec, out / f"model_{k}_parameters.xml"))


def _names(data: Data) -> list[str]:
    return [e.name for e in data.train]


@on_one_blas_thread
def improve(
    spec: mujoco.MjSpec,
    experiments: Sequence[Experiment],
    *,
    out: str | Path,
    reference: mujoco.MjSpec | None = None,
    priors: PriorWidths | None = DEFAULT_PRIORS,
    effects: Sequence[str] | None = None,
    max_effects: int = 3,
    max_nfev: int = 8,
    executor: Executor | None = None,
    quiet: bool = False,
    on_round: Callable[[Round], None] | None = None,
    stated_priors: bool | None = None,
    shapes: bool = False,
) -> Improvement:
    """Rounds of diagnosis and refit (module doc) on ``spec``, models written to ``out``.
    ``reference``: the priors' centre and the joint refit's second start (default ``spec``);
    ``stated_priors`` (default: whether ``reference`` is given) selects the refits' estimators
    (identification.diagnosis.refit.estimators); ``on_round`` is called after each round;
    ``shapes`` runs the shape step after each accepted effect (its refits cost two to four more a
    round, some at a finer timestep)."""
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stated = reference is not None if stated_priors is None else stated_priors
    reference = reference if reference is not None else spec
    executor = executor if executor is not None else LocalExecutor(1)
    data: Data | None = None
    rounds: list[Round] = []
    model, null, final = spec, None, None
    try:
        for k in range(1, max_effects + 2):
            say(f"improve: round {k}", quiet=quiet)
            if data is None:
                data = diagnosis_data(model, experiments)  # which runs are chaotic depends on the model
            s = search(model, experiments, reference=reference, priors=priors, effects=effects, executor=executor,
                       null=null, data=data, max_nfev=max_nfev, stated_priors=stated, polish=False,
                       quiet=quiet)  # fmt: skip
            accepted = s.accepted
            if accepted is None or k > max_effects:
                rounds.append(_last_round(k, s, out))
                final = rounds[-1].model or final
                if on_round:
                    on_round(rounds[-1])
                break
            clock = Stopwatch()
            with clock.phase("windows"):
                ahead = diagnosis_data(accepted.spec, experiments)  # the runs chaotic on the new structure
            same = _names(ahead) == _names(data)
            data = ahead
            with clock.phase("joint refit"):
                joint = joint_refit(accepted, data, reference=reference, priors=priors, max_nfev=max_nfev,
                                    executor=executor, stated_priors=stated, same_windows=same)  # fmt: skip
            with clock.phase("backward step"):
                joint, removed = backward(joint, (accepted.added.effect, accepted.added.joint), data,  # type: ignore[union-attr]
                                          reference=reference, priors=priors, max_nfev=max_nfev, executor=executor,
                                          stated_priors=stated)  # fmt: skip
                joint, simpler = simplified(joint, data, reference=reference, priors=priors, max_nfev=max_nfev,
                                            executor=executor, stated_priors=stated)  # fmt: skip
            kept = kept_effect((accepted.added.effect, accepted.added.joint), simpler)  # type: ignore[union-attr]
            shaped: tuple[ShapeFit, ...] = ()
            if shapes:
                with clock.phase("shape step"):
                    joint, shaped = shape_step(joint, kept, data, reference=reference, priors=priors,
                                               max_nfev=max_nfev, executor=executor, stated_priors=stated)  # fmt: skip
            final = save_model(joint.spec, out / f"model_{k}_{kept[0]}.xml")  # before anything Ctrl-C could stop
            with clock.phase("joint refit test windows"):
                joint = tested(joint, data)  # the one refit of these steps looked at on the held-out runs
            rounds.append(Round(k, s, joint, removed, final, shaped, simpler, phases=clock.phases))
            if on_round:
                on_round(rounds[-1])
            model, null = joint.spec, joint
    except KeyboardInterrupt:
        return Improvement(tuple(rounds), final, interrupted=True, seconds=time.perf_counter() - t0)
    return Improvement(tuple(rounds), final, seconds=time.perf_counter() - t0)
