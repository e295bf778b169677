"""Identification of a model that is not in the rotpend form: one MAP fit of a hinge chain's
physical parameters under priors (:func:`identify_rig`), its result and how it is printed.

The rotpend's stages (identification.staged) need its held-joint experiments and combinations;
another rig's MJCF is fitted here, on every open-loop train run whole, and the priors fix what
the data leave open.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from identification.experiments import Experiment
from identification.fitting import FitParameter, FitResult, fit
from identification.rig_parameters import (
    DEFAULT_PRIORS,
    NOT_SEPARABLE,
    PriorWidths,
    format_posterior,
    not_separable,
    posterior_rows,
    rig_fit_parameters,
)
from identification.stage_fit import (
    FTOL,
    MAX_NFEV,
    StageResult,
    effect_coordinates,
    finite,
    fit_with_bar,
    interval_of,
    run_fields,
)
from identification.tables import FitTable, fit_table
from twin.effects import effects_present
from twin.errors import DatasetError
from twin.progress import say
from twin.reproducible import on_one_blas_thread


@dataclass(frozen=True)
class RigIdentifyResult:
    """:func:`identify_rig`'s result: the fitted spec, its parameters (with their priors and bounds),
    the one MAP fit (as the only stage), the noise sd per joint that weighted it, the fit tables."""

    spec: mujoco.MjSpec
    parameters: tuple[FitParameter, ...]
    stages: tuple[StageResult, ...]
    noise: dict[str, float]
    tables: tuple[FitTable, ...]
    interrupted: bool
    seconds: float
    steps: int
    physics_seconds: float = 0.0
    effects: tuple[tuple[str, str, float], ...] = ()
    interrupted_at: str = ""

    @property
    def fit(self) -> FitResult:
        return self.stages[-1].fit

    def effect_interval(self, effect: str, joint: str) -> tuple[float, float] | None:
        return interval_of(self.stages, f"{effect}@{joint}")  # type: ignore[arg-type]


_RIG_TITLE = "MAP fit of the rig's physical parameters: every open-loop train run, whole"


def _fit_runs(experiments: Sequence[Experiment], split: str) -> list[Experiment]:
    """The open-loop runs of a split, every kind (``other`` included): a closed-loop record replayed
    open loop leaves its stabilized equilibrium at the first error (it is for ``rotpend arx``)."""
    return [e for e in experiments if e.split == split and e.kind != "closed_loop"]


def _rig_tables(spec: mujoco.MjSpec, experiments: Sequence[Experiment], known: dict, preds: dict,
                nthread: int) -> tuple[list[FitTable], int, float]:  # fmt: skip
    """NRMSE tables per kind over the open-loop runs, each run from its estimated initial state (the
    train runs' from the fit, the test runs' estimated on the fitted model)."""
    scored = [e for e in experiments if e.kind != "closed_loop"]
    todo = [e for e in scored if e.name not in preds]
    steps, physics = 0, 0.0
    if todo:
        ev = fit(spec, todo, [], estimate_initial=True, estimate_initial_angles=True,
                 initial=[known.get(e.name) for e in todo], max_nfev=10, ftol=FTOL, nthread=nthread)  # fmt: skip
        steps, physics = ev.steps, ev.physics_seconds
        preds = {**preds, **{e.name: y for e, y in zip(todo, ev.predictions, strict=True)}}
    tables = []
    for kind in dict.fromkeys(e.kind for e in scored):
        exps = [e for e in scored if e.kind == kind]
        tables.append(fit_table(f"runs of kind {kind}", exps, [preds[e.name] for e in exps]))
    return tables, steps, physics


@on_one_blas_thread
def identify_rig(
    spec: mujoco.MjSpec,
    experiments: Sequence[Experiment],
    *,
    priors: PriorWidths | None = DEFAULT_PRIORS,
    reference: mujoco.MjSpec | None = None,
    max_nfev: int = MAX_NFEV,
    nthread: int = 2,
    quiet: bool = False,
    tables: bool = True,
    fresh_intervals: bool = True,
) -> RigIdentifyResult:
    """Identification of a model that is not in the rotpend form: one MAP fit, on every open-loop
    train run whole (kind ``other`` included, each run's initial angles and velocities estimated),
    of the chain's physical parameters (identification.rig_parameters: masses, centre-of-mass
    offsets, axis inertias, hinge damping, filtered motors' gain and lag; a torque source has none)
    under Gaussian priors centred on ``reference``'s values (default ``spec``'s own: the published
    ones), plus the size of every effect in the model. The data residuals are divided by each
    joint's noise sd (identification.diagnosis.noise.noise_floor) so that data and priors weigh as a
    posterior does. The rotpend's stages need its held-joint experiments and combinations; here
    the priors fix what the data leave open (the (m, c, I) split of a link) and say so
    (:func:`identification.rig_parameters.not_separable`)."""
    from identification.diagnosis.noise import noise_floor

    t_start = time.perf_counter()
    train = _fit_runs(experiments, "train")
    if not train:
        raise DatasetError("dataset: no open-loop train experiments to identify from (closed-loop records are not used)")
    noise = noise_floor(train)
    params = rig_fit_parameters(spec, priors=priors, reference=reference) + effect_coordinates(spec, "polish")
    say(f"identify: {spec.modelname or 'the model'} is not in the rotpend form: one MAP fit of "
         f"{len(params)} physical parameters on {len(train)} whole runs", quiet=quiet)  # fmt: skip
    t0 = time.perf_counter()
    result, where = fit_with_bar(_RIG_TITLE, quiet, spec, train, params, estimate_initial=True,
                                  estimate_initial_angles=True, weights={j: 1.0 / s for j, s in noise.items()},
                                  max_nfev=max_nfev, ftol=FTOL, nthread=nthread,
                                  fresh_jacobian=fresh_intervals)  # fmt: skip
    stage = StageResult(_RIG_TITLE, tuple(e.name for e in train), result, None, time.perf_counter() - t0)
    steps, physics, fit_tables = result.steps, result.physics_seconds, []
    interrupted = result.interrupted
    if tables and not interrupted:
        known = {e.name: dict(i) for e, i in zip(train, result.initial, strict=True)}
        preds = {e.name: y for e, y in zip(train, result.predictions, strict=True)}
        try:
            fit_tables, more, seconds = _rig_tables(result.spec, experiments, known, preds, nthread)
        except KeyboardInterrupt:
            interrupted, where = True, "the fit tables, after the fit: the model is complete, the tables are not"
        else:
            steps, physics = steps + more, physics + seconds
    return RigIdentifyResult(
        spec=result.spec, parameters=tuple(params), stages=(stage,), noise=noise, tables=tuple(fit_tables),
        interrupted=interrupted, seconds=time.perf_counter() - t_start, steps=steps, physics_seconds=physics,
        effects=tuple((n, j, float(v)) for n, j, v in effects_present(result.spec)), interrupted_at=where,
    )  # fmt: skip


def rig_result_dict(result: RigIdentifyResult) -> dict[str, object]:
    """Everything :func:`format_rig_result` prints, as JSON-able data."""
    f = result.fit
    rows = posterior_rows(f, result.parameters)
    for row in rows:
        row["interval95"] = [finite(v) for v in row["interval95"]]  # type: ignore[union-attr]
    return {
        "title": result.stages[-1].title,
        "experiments": list(result.stages[-1].experiments),
        "parameters": rows,
        "names": list(f.names),
        "posterior_correlation": [[finite(v) for v in row] for row in np.asarray(f.correlation).tolist()],
        "not_separable": [[a, b, r] for a, b, r in not_separable(f)],
        "not_separable_threshold": NOT_SEPARABLE,
        "not_identifiable": ["(m, c, I) within a link: the data fix combinations of them; the prior decides the split"],
        "noise_sd_rad": result.noise,
        "cost": f.cost,
        "sigma": f.sigma,
        "iterations": f.njev,
        "message": f.message,
        **run_fields(result),
    }


def format_rig_result(result: RigIdentifyResult) -> str:
    f = result.fit
    s = result.stages[-1]
    diverged = f", {f.diverged} trial simulations diverged (rejected)" if f.diverged else ""
    lines = [
        f"{s.title}: {len(s.experiments)} runs, {f.njev} iterations, {s.seconds:.1f} s, "
        f"residual sigma {f.sigma:.3g} noise sd ({f.message}){diverged}",
        "  data weighted by the noise sd per joint: " + ", ".join(f"{j} {v:.3g} rad" for j, v in result.noise.items()),
        "  (m, c, I) within a link are not separable from angle data: the prior decides their split",
    ]
    lines += format_posterior(f, result.parameters)
    lines += [t.format() for t in result.tables]
    lines.append(f"identify: {result.seconds:.1f} s, {result.steps} simulated steps"
                 + (f" (interrupted in {result.interrupted_at})" if result.interrupted else ""))  # fmt: skip
    return "\n".join(lines)


def rig_xml(result: RigIdentifyResult, source: str) -> str:
    """The fitted MJCF (exact numbers), headed by a comment naming the fit and its parameters."""
    from twin.parameters import to_xml

    head = [f"Identified by rotpend identify from {source} (MAP fit under priors from the model's own values)."]
    for row in posterior_rows(result.fit, result.parameters):
        lo, hi = row["interval95"]  # type: ignore[misc]
        head.append(f"{row['name']} = {row['value']:.6g} {row['unit']}, 95% [{lo:.6g}, {hi:.6g}]"
                    + (f", at its {row['at_bound']} bound" if row["at_bound"] else ""))  # fmt: skip
    comment = "<!--\n  " + "\n  ".join(h.replace("--", "- -") for h in head) + "\n-->\n"
    return comment + to_xml(result.spec)
