"""``rotpend compare DATA --model M``: simulate every experiment on a model and score it.

Open-loop runs replay their recorded command (:func:`identification.experiments.predict`, batched
per held-joint structure). Closed-loop records re-run their controller in the loop against the
model (:func:`twin.loop.run_loop`), since replaying the recorded command of a stabilized unstable
equilibrium diverges. Scores per experiment and signal: NRMSE = ||y - y_hat|| / ||y - mean(y)||
(0 is perfect) and fit% = 100 (1 - NRMSE), named as such (NOTES erratum 5), with averages per split.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from identification.experiments import (
    Experiment,
    apply_measurement_effects,
    compile_for,
    predict,
    timing_notes,
)
from identification.metrics import nrmse
from twin.errors import DatasetError, ModelError


@dataclass(frozen=True)
class SignalScore:
    """One experiment's one free signal: NRMSE (0 perfect), fit% = 100 (1 - NRMSE), RMS error (rad)."""

    experiment: str
    kind: str
    split: str
    signal: str
    nrmse: float
    fit_percent: float
    rms: float

    def as_dict(self) -> dict[str, object]:
        return {
            "experiment": self.experiment,
            "kind": self.kind,
            "split": self.split,
            "signal": self.signal,
            "nrmse": _num(self.nrmse),
            "fit_percent": _num(self.fit_percent),
            "rms_rad": _num(self.rms),
        }


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class Comparison:
    """Scores of a model on a set of experiments, with the simulated outputs (N_i, ny) per run."""

    model: str
    experiments: tuple[Experiment, ...] = field(repr=False)
    predictions: tuple[np.ndarray, ...] = field(repr=False)
    scores: tuple[SignalScore, ...]
    notes: tuple[str, ...] = ()
    initial: str = "given"  # how each run started: "rest", "estimate" (fitted to it) or "given"

    def __post_init__(self) -> None:
        if len(self.experiments) != len(self.predictions):
            raise ValueError("Comparison: one prediction per experiment expected")
        for e, p in zip(self.experiments, self.predictions, strict=True):
            if p.shape != e.y.shape:
                raise ValueError(
                    f"Comparison: prediction of {e.name} has shape {p.shape}, expected {e.y.shape}"
                )

    def mean_nrmse(self, split: str | None = None, *, signal: str | None = None) -> float:
        """Mean NRMSE over the scores of ``split`` (train/test/None for all), ignoring NaN."""
        vals = [
            s.nrmse
            for s in self.scores
            if (split is None or s.split == split) and (signal is None or s.signal == signal)
        ]
        vals = [v for v in vals if math.isfinite(v)]
        return float(np.mean(vals)) if vals else float("nan")

    def score(self, experiment: str, signal: str) -> SignalScore:
        for s in self.scores:
            if s.experiment == experiment and s.signal == signal:
                return s
        raise KeyError(f"no score for {experiment}/{signal}")

    def averages(self) -> dict[str, dict[str, float | None]]:
        out = {}
        for split in ("train", "test"):
            label, m = split_mean(self, split)
            out[split] = {"nrmse": _num(m), "fit_percent": _num(100.0 * (1.0 - m)), "label": label}
        return out

    def as_dict(self) -> dict[str, object]:
        return {
            "model": self.model,
            "scores": [s.as_dict() for s in self.scores],
            "averages": self.averages(),
            "notes": list(self.notes),
        }


def _closed_loop(spec: mujoco.MjSpec, exp: Experiment) -> np.ndarray:
    """Re-run a closed-loop record's controller against ``spec``; returns y_hat (N, ny)."""
    from twin.controllers import make_controller
    from twin.loop import run_loop
    from twin.model import JOINTS, Twin

    settings = dict(exp.controller or {})
    name = str(settings.pop("name", settings.pop("controller", "")))
    if not name:
        raise ModelError(f"{exp.source or exp.name}: closed-loop record names no controller")
    settings = {k: v for k, v in settings.items() if k not in ("sensor", "seed", "duration")}
    controller = make_controller(name, spec, **settings)
    twin = Twin.from_spec(spec, fixed=exp.fixed, source=exp.source or exp.name)
    x0 = np.zeros(5)
    for k, joint in enumerate(JOINTS):
        if joint in exp.outputs:
            x0[2 + k] = float(exp.y[0, exp.outputs.index(joint)])
    duration = float(exp.t[-1] - exp.t[0])
    # fits and candidate searches score diverging trial models as poor fits, not errors
    result = run_loop(twin, controller, x0=x0, duration=duration, h=exp.h, check_divergence=False)
    n = len(exp.t)
    y = np.empty((n, len(exp.outputs)))
    for col, joint in enumerate(exp.outputs):
        theta = result.theta[:n, JOINTS.index(joint)]
        y[:, col] = apply_measurement_effects(twin.model, joint, theta)
    return y


def simulate_experiments(
    spec: mujoco.MjSpec,
    experiments: Sequence[Experiment],
    *,
    initial: Sequence[Mapping[str, tuple[float, float]] | None] | None = None,
    nthread: int = 2,
) -> list[np.ndarray]:
    """y_hat (N_i, ny) per experiment on ``spec``: open loop batched per held-joint set, closed loop
    with the recorded controller in the loop. ``initial`` as in :func:`predict` (open loop only).
    """
    experiments = list(experiments)
    initial = list(initial) if initial is not None else [None] * len(experiments)
    out: list[np.ndarray | None] = [None] * len(experiments)
    groups: dict[tuple, list[int]] = {}
    for i, exp in enumerate(experiments):
        if not replays(exp):
            out[i] = _closed_loop(spec, exp)
            continue
        key = (tuple(sorted(exp.fixed.items())), exp.h)
        groups.setdefault(key, []).append(i)
    for idx in groups.values():
        model = compile_for(spec, experiments[idx[0]])
        preds = predict(
            model, [experiments[i] for i in idx], initial=[initial[i] for i in idx], nthread=nthread
        )
        for i, p in zip(idx, preds, strict=True):
            out[i] = p
    return [p for p in out if p is not None]


def score_predictions(
    experiments: Sequence[Experiment], predictions: Sequence[np.ndarray]
) -> list[SignalScore]:
    """NRMSE, fit% and RMS error per experiment and free signal (held signals carry no information)."""
    scores = []
    for exp, pred in zip(experiments, predictions, strict=True):
        for name in exp.free_outputs:
            col = exp.outputs.index(name)
            y, y_hat = exp.y[:, col], pred[:, col]
            e = nrmse(y, y_hat)
            scores.append(
                SignalScore(
                    experiment=exp.name,
                    kind=exp.kind,
                    split=exp.split,
                    signal=name,
                    nrmse=e,
                    fit_percent=100.0 * (1.0 - e),
                    rms=float(np.sqrt(np.mean((y - y_hat) ** 2))),
                )
            )
    return scores


INITIAL_ITERATIONS = 5
"""Iterations (each run its own fit, identification.per_run) of the initial-state estimate behind every x0-fitted score."""


def replays(exp: Experiment) -> bool:
    """Whether a run replays its recorded command (a closed-loop record with a controller re-runs it)."""
    return not (exp.kind == "closed_loop" and exp.controller)


def open_loop(experiments: Sequence[Experiment]) -> list[Experiment]:
    """The runs that replay their recorded command (:func:`replays`)."""
    return [e for e in experiments if replays(e)]


def fitted_states(
    spec: mujoco.MjSpec, experiments: Sequence[Experiment], *, weights: Mapping[str, float] | None = None,
    nthread: int = 2,
) -> tuple[list[dict[str, tuple[float, ...]]], list[np.ndarray]]:
    """Each run's fitted initial state {joint: (angle, velocity[, play])} and its y_hat, the
    model's parameters held (:data:`INITIAL_ITERATIONS` iterations, residuals weighted by
    ``weights`` by output name). With a backlash in ``spec`` from two starts, the play centred and
    the play at the best of a grid across the gap (identification.fitting.fit ``scan_plays``: the
    cost is multimodal in it), and each run takes the end of lower cost: the runs' states are
    separate unknowns, so the better one of each run is a better estimate of all of them."""
    from identification.fitting import backlash_joints, fit

    options = {"estimate_initial": True, "estimate_initial_angles": True, "weights": weights,
               "max_nfev": INITIAL_ITERATIONS, "nthread": nthread, "uncertainties": False}  # fmt: skip
    first = fit(spec, experiments, [], **options)
    states, preds = [dict(s) for s in first.initial], list(first.predictions)
    # a run without a play (its backlash joint held) would only repeat its first fit
    gapped = backlash_joints(spec)
    played = [i for i, e in enumerate(experiments) if gapped.intersection(e.free_outputs)]
    if not played:
        return states, preds
    second = fit(spec, [experiments[i] for i in played], [], scan_plays=True, **options)
    for k, i in enumerate(played):
        if second.run_cost[k] < first.run_cost[i]:
            states[i], preds[i] = dict(second.initial[k]), second.predictions[k]
    return states, preds


def estimated_predictions(
    spec: mujoco.MjSpec, experiments: Sequence[Experiment], *, nthread: int = 2
) -> list[np.ndarray]:
    """y_hat of open-loop ``experiments`` on ``spec``, each from the initial angles and velocities of
    its free joints fitted together with the others' (:data:`INITIAL_ITERATIONS` iterations; the
    model's parameters held), as MATLAB ``compare`` estimates them on validation data: the first
    reading carries sensor noise and the release velocity is unknown, and either error persists
    through a lightly damped swing (:func:`fitted_states`). A model whose fit cannot start (a run
    it cannot simulate) gives the runs from rest at their first reading. The result depends on the
    set of runs fitted together: every caller fits one split's open-loop runs, in dataset order."""
    from twin.mjwarnings import collected_warnings

    try:
        return fitted_states(spec, experiments, nthread=nthread)[1]
    except (ModelError, ValueError):
        with collected_warnings():
            return simulate_experiments(spec, experiments, initial=None, nthread=nthread)


def _estimated(spec: mujoco.MjSpec, experiments: Sequence[Experiment], nthread: int) -> list[np.ndarray]:
    """Every run's y_hat: open-loop runs from x0 fitted per split (:func:`estimated_predictions`),
    closed-loop records from rest with their controller in the loop."""
    out: list[np.ndarray | None] = [None] * len(experiments)
    for split in dict.fromkeys(e.split for e in open_loop(experiments)):
        idx = [i for i, e in enumerate(experiments) if replays(e) and e.split == split]
        for i, p in zip(idx, estimated_predictions(spec, [experiments[i] for i in idx], nthread=nthread),
                        strict=True):  # fmt: skip
            out[i] = p
    for i, e in enumerate(experiments):
        if out[i] is None:
            out[i] = _closed_loop(spec, e)
    return [p for p in out if p is not None]


def compare(
    spec: mujoco.MjSpec,
    experiments: Sequence[Experiment],
    *,
    model_name: str = "<spec>",
    initial: Sequence[Mapping[str, tuple[float, float]] | None] | str = "estimate",
    nthread: int = 2,
) -> Comparison:
    """Simulate ``experiments`` on ``spec`` and score them (see :class:`Comparison`).

    ``initial``: "estimate" fits each open-loop run's initial state on the model, the runs of one
    split together (:func:`estimated_predictions`: the test runs' scores are then
    :func:`test_error`'s), "rest" starts each run at rest from its first reading, or a sequence
    as in :func:`predict`.
    """
    experiments = tuple(experiments)
    if not experiments:
        raise ValueError("compare: no experiments")
    how = initial if isinstance(initial, str) else "given"
    if initial == "estimate":
        preds = _estimated(spec, experiments, nthread)
    elif initial == "rest" or not isinstance(initial, str):
        preds = simulate_experiments(spec, experiments, initial=None if initial == "rest" else initial,
                                     nthread=nthread)  # fmt: skip
    else:
        raise ValueError(f"compare: initial {initial!r} must be 'estimate', 'rest' or a sequence")
    notes = timing_notes(experiments)
    for exp, p in zip(experiments, preds, strict=True):
        if not np.all(np.isfinite(p)):
            notes.append(f"{exp.name}: simulation diverged (non-finite angles)")
    return Comparison(
        model=model_name,
        experiments=experiments,
        predictions=tuple(preds),
        scores=tuple(score_predictions(experiments, preds)),
        notes=tuple(notes),
        initial=how,
    )


@dataclass(frozen=True)
class HeldOutNRMSE:
    """The test NRMSE of a model: the mean NRMSE over the free signals of the open-loop test runs,
    each simulated from initial angles and velocities fitted to it (the test runs together,
    :func:`estimated_predictions`), the model's parameters held. Closed-loop test records re-run
    their controller from rest, which scores the controller as much as the model: they are left
    out (``left_out``) and shown in ``rotpend compare``'s table only. A run whose simulation
    diverges scores no NRMSE and is named in ``diverged``.

    This one number is what compare, diagnose and add-effect print under
    :data:`identification.report.TEST_X0_FITTED`, and what the diagnosis ranks the model under
    test by."""

    nrmse: float
    runs: tuple[str, ...]
    left_out: tuple[str, ...] = ()
    diverged: tuple[str, ...] = ()
    predictions: tuple[np.ndarray, ...] = field(default=(), repr=False, compare=False)

    @property
    def label(self) -> str:
        from identification.report import TEST_X0_FITTED

        return TEST_X0_FITTED

    def as_dict(self) -> dict[str, object]:
        return {"label": self.label, "nrmse": _num(self.nrmse), "runs": list(self.runs),
                "left_out": list(self.left_out), "diverged": list(self.diverged)}  # fmt: skip


def held_out_nrmse(
    spec: mujoco.MjSpec, experiments: Sequence[Experiment], *, nthread: int = 2
) -> HeldOutNRMSE:
    """The test NRMSE of ``spec`` on ``experiments`` (:class:`HeldOutNRMSE`)."""
    tests = [e for e in experiments if e.split == "test"]
    runs = open_loop(tests)
    if not runs:
        raise DatasetError("the dataset has no open-loop test runs to score the model on (dataset split)")
    preds = estimated_predictions(spec, runs, nthread=nthread)
    return _held_out(runs, preds, left_out=[e.name for e in tests if not replays(e)])


def held_out_from(comparison: Comparison) -> HeldOutNRMSE:
    """:func:`held_out_nrmse` of a comparison made with ``initial="estimate"`` (the same predictions)."""
    if comparison.initial != "estimate":
        raise ValueError(f"held_out_from: the comparison started its runs as {comparison.initial!r}, not 'estimate'")
    pairs = [(e, p) for e, p in zip(comparison.experiments, comparison.predictions, strict=True) if e.split == "test"]
    runs = [(e, p) for e, p in pairs if replays(e)]
    if not runs:
        raise DatasetError("the dataset has no open-loop test runs to score the model on (dataset split)")
    return _held_out([e for e, _ in runs], [p for _, p in runs],
                     left_out=[e.name for e, _ in pairs if not replays(e)])  # fmt: skip


def _held_out(runs: Sequence[Experiment], preds: Sequence[np.ndarray], *, left_out: Sequence[str]) -> HeldOutNRMSE:
    scores = score_predictions(runs, preds)
    vals = [s.nrmse for s in scores if math.isfinite(s.nrmse)]
    return HeldOutNRMSE(
        nrmse=float(np.mean(vals)) if vals else float("nan"),
        runs=tuple(e.name for e in runs),
        left_out=tuple(left_out),
        diverged=tuple(e.name for e, p in zip(runs, preds, strict=True) if not np.all(np.isfinite(p))),
        predictions=tuple(preds),
    )


def held_out_line(h: HeldOutNRMSE) -> str:
    """The headline: ``test NRMSE, x0 fitted 0.0621 (3 open-loop test runs; ...)``."""
    extra = f"; closed-loop records left out: {', '.join(h.left_out)}" if h.left_out else ""
    extra += f"; diverged: {', '.join(h.diverged)}" if h.diverged else ""
    return f"{h.label} {h.nrmse:.4f} ({len(h.runs)} open-loop test runs{extra})"


def format_table(comparison: Comparison, *, other: Comparison | None = None) -> str:
    """Plain-text table per experiment and signal; with ``other`` a before/after table."""
    lines = []
    if other is None:
        lines.append(f"{'experiment':<22} {'kind':<11} {'split':<5} {'signal':<7} {'NRMSE':>8} {'fit%':>7}")
        for s in comparison.scores:
            lines.append(
                f"{s.experiment:<22} {s.kind:<11} {s.split:<5} {s.signal:<7} {s.nrmse:8.4f} {s.fit_percent:7.1f}"
            )
    else:
        lines.append(
            f"{'experiment':<22} {'split':<5} {'signal':<7} {'NRMSE before':>12} {'NRMSE after':>12} {'x better':>9}"
        )
        for s in comparison.scores:
            a = other.score(s.experiment, s.signal)
            ratio = s.nrmse / a.nrmse if a.nrmse > 0 else math.inf
            lines.append(
                f"{s.experiment:<22} {s.split:<5} {s.signal:<7} {s.nrmse:12.4f} {a.nrmse:12.4f} {ratio:9.1f}"
            )
    for split in ("train", "test"):
        label, m = split_mean(comparison, split)
        if other is None:
            lines.append(f"mean {label} {m:.4f}   fit% {100 * (1 - m):.1f}")
        else:
            a = split_mean(other, split)[1]
            lines.append(f"mean {label} {m:.4f} -> {a:.4f}   fit% {100 * (1 - m):.1f} -> {100 * (1 - a):.1f}")
    closed = [e.name for e in comparison.experiments if not replays(e)]
    if comparison.initial == "estimate" and closed:
        lines.append(f"closed-loop records (from rest, their controller in the loop) are not in the x0-fitted means: "
                     f"{', '.join(closed)}")  # fmt: skip
    lines.extend(comparison.notes)
    return "\n".join(lines)


def split_mean(comparison: Comparison, split: str) -> tuple[str, float]:
    """(label, mean NRMSE) of a split, named by how its runs started (identification.report):
    from rest over every run of the split; with initial states fitted over its open-loop runs (the
    test split's is :func:`held_out_from`'s number); with given states over every run."""
    from identification.report import TEST_FROM_REST, TEST_X0_FITTED, TRAIN_FROM_REST, TRAIN_X0_FITTED

    if comparison.initial == "estimate":
        runs = {e.name for e in open_loop(comparison.experiments) if e.split == split}
        vals = [s.nrmse for s in comparison.scores if s.experiment in runs and math.isfinite(s.nrmse)]
        label = TEST_X0_FITTED if split == "test" else TRAIN_X0_FITTED
        return label, float(np.mean(vals)) if vals else float("nan")
    if comparison.initial == "rest":
        label = TEST_FROM_REST if split == "test" else TRAIN_FROM_REST
    else:
        label = f"{split} NRMSE, x0 given"
    return label, comparison.mean_nrmse(split)


# -- CLI ------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", help="dataset folder (dataset.toml) or its dataset.toml")
    parser.add_argument("--model", required=True, help="MJCF model to compare")
    parser.add_argument("--json", action="store_true", help="print the scores as JSON")
    parser.add_argument("--report", metavar="DIR", help="write plots and an HTML report to DIR")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress on stderr (compare prints none: accepted as by the other long commands)")  # fmt: skip
    parser.add_argument(
        "--initial",
        choices=("estimate", "rest"),
        default="estimate",
        help="initial state of each run: fitted on the model (default, as MATLAB compare) or at rest",
    )


def load_inputs(data: str, model: str) -> tuple[mujoco.MjSpec, list[Experiment]]:
    """The model's spec and the dataset's experiments (errors name the file)."""
    from identification.dataset import load_dataset
    from twin.model import load_spec

    spec = load_spec(model)
    dataset = load_dataset(data, model_spec=spec)
    return spec, list(dataset.experiments)


def run(args: argparse.Namespace) -> int:
    spec, experiments = load_inputs(args.data, args.model)
    comparison = compare(spec, experiments, model_name=str(args.model), initial=args.initial)
    if args.report:
        from identification.plots import plot_comparison
        from identification.report import write_report

        out = Path(args.report)
        out.mkdir(parents=True, exist_ok=True)
        images = plot_comparison(comparison, out)
        page = write_report(
            out / "compare.html",
            title=f"rotpend compare: {Path(args.model).name} on {args.data}",
            sections=[comparison_section(comparison, images=images)],
        )
        print(f"report: {page}", file=sys.stderr)
    held = None
    if open_loop([e for e in experiments if e.split == "test"]):
        held = held_out_from(comparison) if args.initial == "estimate" else held_out_nrmse(spec, experiments)
    if args.json:
        print(json.dumps({**comparison.as_dict(), "test_nrmse": held.as_dict() if held else None}, indent=2))
    else:
        print(format_table(comparison))
        print(held_out_line(held) if held else "no open-loop test runs: no test NRMSE (dataset split)")
    return 0


def comparison_section(
    comparison: Comparison, *, images: Sequence[Path] = (), heading: str = "Model against data"
):
    """A report section: the NRMSE / fit% table and the measured-vs-simulated plots, the NRMSE
    named by how the runs started (identification.report.MEASURES)."""
    from identification.report import MEASURES, Section, Table, nrmse_label

    label = nrmse_label(comparison.initial)
    rows = [
        [s.experiment, s.kind, s.split, s.signal, f"{s.nrmse:.4f}", f"{s.fit_percent:.1f}"]
        for s in comparison.scores
    ]
    for split in ("train", "test"):
        m = split_mean(comparison, split)[1]
        rows.append([f"mean {split}", "", split, "all", f"{m:.4f}", f"{100 * (1 - m):.1f}"])
    return Section(
        heading=heading,
        text=[f"Model {comparison.model}. {label}: {MEASURES[label]}", *list(comparison.notes)],
        tables=[Table(header=["experiment", "kind", "split", "signal", label, "fit%"], rows=rows)],
        images=list(images),
    )
