"""``rotpend demo [--out DIR] [--seed N]``: the whole workbench end to end on the built-in defaults.

1. the virtual lab writes a seed-like dataset with the seed's suspects hidden (3.2): dry friction
   between the links (theta2) and backlash between motor and link 1;
2. staged identification fits the nominal MJCF to it;
3. compare scores the fitted model (NRMSE / fit% per experiment and signal);
4. improve (identification.diagnosis.improve): diagnose, add the missing effect, refit every
   parameter and effect together under the priors of the shipped model (the seed's measured
   values), re-test the earlier effects, and again, until a round's decision is not
   ``effect_missing`` (at most ``rounds`` effects), the error falling each time;
5. LQR (up-up) and PID (down-down) run on the final twin with MCAP logs; the LQR log is replayed;
6. one HTML report, and a short summary on stdout.

The truth of the virtual lab is read only at the very end, to print what was hidden beside what
was found; nothing before that sees it.
"""

from __future__ import annotations

import argparse
import json
import math
import time
import tomllib
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from twin.cli import random_seed
from twin.errors import OptionError
from twin.progress import Progress, say

if TYPE_CHECKING:
    from identification.compare import HeldOutNRMSE
    from identification.experiments import Experiment

DEFAULT_OUT = Path("rotpend-demo")
HIDDEN = {"dry_friction": 5e-4, "backlash": 0.03}  # N m on theta2; rad on theta1 (their default joints)
CONTROL_SECONDS = 5.0


@dataclass(frozen=True)
class Step:
    """One round: the effect added (None: the diagnosis found none), its size, and the mean NRMSE of
    the model it leaves: ``before``/``after`` test and ``after_train`` train, each run from rest
    (identification.report.TEST_FROM_REST); ``after_x0`` test, each run from an initial state fitted
    to it, as the diagnosis scored that model (identification.report.TEST_X0_FITTED; NaN if none)."""

    effect: str | None
    joint: str
    value: float
    before: float
    after: float
    verdict: str
    model: Path | None
    after_train: float = math.nan
    after_x0: float = math.nan


@dataclass(frozen=True)
class DemoResult:
    """Where the files are and what was found."""

    out: Path
    dataset: Path
    fitted: Path
    final: Path
    report: Path
    steps: tuple[Step, ...]
    table: tuple[
        tuple[str, float, tuple[float, ...]], ...
    ]  # (experiment/signal, identified, after each step)
    hidden: dict[str, float]
    control: dict[str, dict[str, float]]
    replay: dict[str, dict[str, float]]
    seconds: dict[str, float] = field(default_factory=dict)
    found: tuple[tuple[str, str, float], ...] = ()  # effects in the final model: (effect, joint, size)
    # (effect, joint, combination, found size / combination, hidden size / true combination): the
    # scale-free comparison of torque-like sizes (twin.effects.size_scale)
    relative: tuple[tuple[str, str, str, float, float], ...] = ()
    # the improve step's wall seconds by phase, summed over its rounds (identification.diagnosis.improve)
    phases: dict[str, float] = field(default_factory=dict)


def _say(msg: str, *, since: float | None = None, quiet: bool = False) -> None:
    """A progress line on stderr (above any bar); with ``since`` (a perf_counter time) it ends with the time elapsed."""
    if since is not None:
        minutes, seconds = divmod(int(time.perf_counter() - since), 60)
        msg = f"{msg}  [{minutes}:{seconds:02d} elapsed]"
    say(msg, quiet=quiet)


def run_demo(
    out: str | Path = DEFAULT_OUT,
    *,
    seed: int = 0,
    hidden: dict[str, float] | None = None,
    rounds: int = 3,
    workers: int = 2,
    max_nfev: int = 8,
    quiet: bool = False,
) -> DemoResult:
    """Run the demo into folder ``out`` (created; files in it are overwritten). See module doc.
    Progress goes to stderr (a bar over the steps on a terminal) unless ``quiet``."""
    from identification.compare import compare
    from identification.dataset import load_dataset
    from identification.lab import make_lab_dataset, truth_paths
    from identification.report import write_report
    from identification.staged import identify
    from twin.effects import effects_present
    from twin.files import atomic_write
    from twin.model import load_spec
    from twin.parameters import save_model

    hidden = dict(HIDDEN if hidden is None else hidden)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    steps = _Steps(quiet)
    data = out / "data"
    with steps.step("lab", f"[1/6] virtual lab: hiding {', '.join(f'{k}={v:g}' for k, v in hidden.items())} -> {data}"):
        make_lab_dataset(data, effects=hidden, seed=seed)
        experiments = list(load_dataset(data, model_spec=load_spec()).experiments)
    with steps.step("identify", "[2/6] staged identification of the nominal model"):
        # only the fitted model is used: no fit tables, intervals from the last stage only (the same fit)
        ident = identify(load_spec(), experiments, quiet=True, tables=False, stage_intervals=False)
        fitted = save_model(ident.spec, out / "fitted.xml")
    with steps.step("compare", "[3/6] compare the identified model with the data"):
        spec = load_spec(fitted)
        first = compare(spec, experiments, model_name="identified", initial="rest")
    with steps.step("diagnose", "[4/6] improve: diagnose, add the missing effect, refit, again", status="improve"):
        rounds_done, comparisons, sections, spec, final, first_x0, phases = _improve_phase(
            spec, experiments, first, out, fitted, rounds=rounds, workers=workers, max_nfev=max_nfev, quiet=quiet)
    with steps.step("control", "[5/6] LQR and PID on the final twin, MCAP logs, replay"):
        control, traces, replay = _control_phase(spec, final, out)
    with steps.step("total", "[6/6] report", status="report", since_start=True):
        truth = _truth(data)
        found = _found_section(rounds_done, first, first_x0, fitted.name, hidden, truth_paths(data)[0].name)
        report = write_report(out / "report.html",
                              title="rotpend demo: see where the model fails, find the missing effect, watch the error fall",
                              sections=[found, *sections, _control_section(control, traces, replay, final.name)],
                              subtitle=f"seed {seed}; dataset {data}; truth {truth.get('truth', {}).get('model', '')}")  # fmt: skip
    steps.bar.close()
    result = DemoResult(out=out, dataset=data, fitted=fitted, final=final, report=report, steps=tuple(rounds_done),
                        table=_nrmse_table(first, comparisons), hidden=hidden, control=control, replay=replay,
                        seconds=steps.seconds, found=tuple((n, j, float(v)) for n, j, v in effects_present(spec)),
                        relative=_relative_sizes(spec, truth), phases=phases)  # fmt: skip
    atomic_write(out / RESULTS, results_json(result))
    return result


class _Steps:
    """The demo's six numbered steps: each announced (with the time since the first), counted on
    one progress bar and timed into ``seconds`` by its key."""

    def __init__(self, quiet: bool) -> None:
        self.quiet, self.t0 = quiet, time.perf_counter()
        self.seconds: dict[str, float] = {}
        self.bar = Progress("demo", total=6, quiet=quiet, unit="step")

    @contextmanager
    def step(self, key: str, message: str, *, status: str | None = None, since_start: bool = False):
        """Announce ``message`` (the bar's status ``status``, default ``key``), run the block, record
        its seconds under ``key`` (or the seconds since the first step, ``since_start``)."""
        _say(message, since=self.t0, quiet=self.quiet)
        self.bar.update(0, status=status or key)
        t = self.t0 if since_start else time.perf_counter()
        yield
        self.seconds[key] = time.perf_counter() - t
        self.bar.update()


def _improve_phase(spec, experiments: Sequence[Experiment], first, out: Path, fitted: Path, *, rounds: int,
                   workers: int, max_nfev: int, quiet: bool):  # fmt: skip
    """``improve`` on the identified model ``spec`` (file ``fitted``), the shipped model as the
    reference, then each round's model compared with the data. Returns the rounds' steps, the
    comparisons (the identified model's ``first`` and each round's), the report's sections, the
    final spec and its file, the identified model's mean held-out NRMSE from fitted states and
    improve's wall seconds by phase."""
    from identification import plots
    from identification.compare import comparison_section
    from identification.diagnosis.executor import LocalExecutor
    from identification.diagnosis.improve import improve
    from twin.model import load_spec
    from twin.parameters import to_xml

    sections = [comparison_section(first, images=plots.plot_comparison(first, out, prefix="identified", max_plots=4),
                                   heading="The identified model against the data")]  # fmt: skip
    # the shipped model is the joint refits' second start; the staged refits alone find backlash
    # (docs/diagnosis.md, stated priors)
    with LocalExecutor(workers) as ex:
        result = improve(spec, experiments, out=out, reference=load_spec(), stated_priors=False, max_effects=rounds,
                         max_nfev=max_nfev, executor=ex, quiet=quiet)  # fmt: skip
        models = [to_xml(load_spec(fitted)), *(r.joint.xml for r in result.rounds if r.joint is not None)]
        first_x0, *held = (h.nrmse for h in ex.map(held_out_of, [(xml, experiments) for xml in models]))
    steps, comparisons, spec, model_path = _rounds(result, experiments, first, out, sections, fitted, held)
    return steps, comparisons, sections, spec, model_path, first_x0, result.phases


def _truth(data: Path) -> dict:
    """The virtual lab's truth file of dataset ``data`` (identification.lab.truth_paths), {} if none."""
    from identification.lab import truth_paths

    path, _ = truth_paths(data)
    return tomllib.loads(path.read_text()) if path.is_file() else {}


def _control_phase(spec, final: Path, out: Path) -> tuple[dict[str, dict[str, float]], dict[str, Path], dict]:
    """LQR from up-up and PID from down-down, each 0.1 rad off on theta1, on the twin of ``spec``
    (file ``final``) with MCAP logs in ``out``; the LQR log replayed closed loop. Returns the final
    errors and peak command per controller, their trace plots and the replay's figures."""
    from identification import plots
    from twin.controllers import make_controller
    from twin.logging import LoopLogger
    from twin.loop import run_loop
    from twin.model import EQUILIBRIA, Twin
    from twin.replay import replay_log

    twin = Twin.from_spec(spec, source=final)
    control, traces = {}, {}
    for name in ("lqr", "pid"):
        eq = "up_up" if name == "lqr" else "down_down"
        theta = np.asarray(EQUILIBRIA[eq]) + np.array([0.1, 0.0])
        res = run_loop(twin, make_controller(name, spec), x0=np.array([0.0, 0.0, theta[0], theta[1], 0.0]),
                       duration=CONTROL_SECONDS, logger=LoopLogger(out / f"{name}.mcap"))  # fmt: skip
        err = res.theta[-1] - np.asarray(EQUILIBRIA[eq])
        control[name] = {"final_error_theta1": float(err[0]), "final_error_theta2": float(err[1]),
                         "peak_abs_u": float(np.max(np.abs(res.u)))}  # fmt: skip
        traces[name] = plots.plot_control(res, out / f"control_{name}.png", target=EQUILIBRIA[eq],
                                          title=f"{name} on {final.name} from {eq} + 0.1 rad on theta1")  # fmt: skip
    return control, traces, replay_log(out / "lqr.mcap", model=final, mode="closed").figures()


def _nrmse_table(first, comparisons: Sequence) -> tuple[tuple[str, float, tuple[float, ...]], ...]:
    """(experiment/signal (split), the identified model's NRMSE, each later model's) per signal."""
    return tuple((f"{e}/{sig} ({first.score(e, sig).split})", first.score(e, sig).nrmse,
                  tuple(c.score(e, sig).nrmse for c in comparisons[1:]))
                 for e, sig in ((sc.experiment, sc.signal) for sc in first.scores))  # fmt: skip


def held_out_of(task: tuple[str, Sequence[Experiment]]) -> HeldOutNRMSE:
    """identification.compare.held_out_nrmse of (model MJCF, experiments): an executor's task."""
    import mujoco

    from identification.compare import held_out_nrmse

    xml, experiments = task
    return held_out_nrmse(mujoco.MjSpec.from_string(xml), experiments)


def _rounds(result, experiments, first, out: Path, sections: list, fitted: Path, held: Sequence[float]):
    """Steps, report sections (appended to ``sections``), comparisons, the final spec and its path
    from the rounds of identification.diagnosis.improve; ``held``: the held-out NRMSE
    (:func:`held_out_of`) of each round's refit, in round order."""
    from identification import plots
    from identification.compare import compare
    from identification.diagnose import search_section
    from identification.diagnosis.text import describe, shape_note
    from identification.report import TEST_FROM_REST, Section, effect_place
    from twin.effects import EFFECTS
    from twin.model import load_spec

    steps, comparisons, current, spec, path = [], [first], first, load_spec(fitted), fitted
    held_out = iter(held)
    for r in result.rounds:
        d = r.decision
        sections.append(search_section(r.search, out, prefix=f"round{r.index}", decision=d,
                                       heading=f"Round {r.index}: which physical effect is missing"))  # fmt: skip
        if r.joint is None:
            steps.append(Step(None, "", 0.0, current.mean_nrmse("test"), current.mean_nrmse("test"), describe(d), None,
                              current.mean_nrmse("train")))  # fmt: skip
            continue
        new = r.joint.spec
        if not d.missing:  # parameters_off: the refit of the model's own structure is kept
            after = compare(new, experiments, model_name="refitted parameters", initial="rest")
            steps.append(Step(None, "", 0.0, current.mean_nrmse("test"), after.mean_nrmse("test"), describe(d),
                              r.model, after.mean_nrmse("train"), next(held_out)))  # fmt: skip
            comparisons.append(after)
            current, spec, path = after, new, r.model
            continue
        effect, _ = r.kept
        after = compare(new, experiments, model_name=f"+{effect}@{d.joint}", initial="rest")
        size = dict(((n, j), v) for n, j, v in r.joint.effects).get((effect, d.joint), d.size)
        steps.append(Step(effect, d.joint, size, current.mean_nrmse("test"), after.mean_nrmse("test"), describe(d),
                          r.model, after.mean_nrmse("train"), next(held_out)))  # fmt: skip
        sections.append(Section(
            heading=f"Round {r.index}: adding {effect_place(effect, d.joint)}",
            text=[f"{EFFECTS[effect].title}: size {size:.4g} {EFFECTS[effect].unit} after the joint refit of every "
                  f"parameter and effect. {TEST_FROM_REST} {current.mean_nrmse('test'):.4f} -> "
                  f"{after.mean_nrmse('test'):.4f} ({r.model.name})."
                  + (f" The backward step removed {', '.join(f'{n}@{j}' for n, j in r.removed)}." if r.removed else "")
                  + "".join(f" The backward step replaced {g}@{j} by {n}@{j}: the test no longer prefers the general one."
                            for g, n, j in r.simplified)
                  + (f" {shape_note(r.shapes)}" if r.shapes else "")],
            images=plots.plot_before_after(current, after, out, prefix=f"round{r.index}_before_after", max_plots=3),
        ))  # fmt: skip
        comparisons.append(after)
        current, spec, path = after, new, r.model
    return steps, comparisons, spec, path


def _relative_sizes(spec, truth: dict) -> tuple[tuple[str, str, str, float, float], ...]:
    """Torque-like effect sizes of the final model and of the truth as ratios to the combination
    that sets their scale (twin.effects.size_scale), read from the model with any gap closed."""
    from identification.staged import gap_closed
    from twin.effects import effects_present, size_scale
    from twin.parameters import read_identifiable

    combos = read_identifiable(gap_closed(spec)).as_dict()
    true_combos = truth.get("identifiable", {})
    hidden = {(row["name"], row["joint"]): float(row["value"]) for row in truth.get("effect", [])}
    out = []
    for name, joint, value in effects_present(spec):
        scale = size_scale(name, joint)
        if scale is None or (name, joint) not in hidden or scale not in true_combos:
            continue
        out.append((name, joint, scale, float(value) / combos[scale], hidden[(name, joint)] / float(true_combos[scale])))
    return tuple(out)


def _headline_rows(steps: Sequence[Step], first, first_x0: float, fitted: str) -> list[list[str]]:
    """One row per model: step, what it adds, its file, and its NRMSE both ways (report MEASURES)."""

    def num(x: float) -> str:
        return f"{x:.4f}" if math.isfinite(x) else "-"

    rows = [["0", "identified (no effects)", fitted, num(first.mean_nrmse("test")),
             num(first.mean_nrmse("train")), num(first_x0)]]  # fmt: skip
    for k, s in enumerate(steps, 1):
        if s.model is None:
            continue
        what = f"+ {s.effect} on {s.joint} ({s.value:.4g})" if s.effect else "no effect missing: parameters refitted"
        rows.append([str(k), what, s.model.name, num(s.after), num(s.after_train), num(s.after_x0)])
    return rows


def _found_section(steps, first, first_x0: float, fitted: str, hidden: dict[str, float], truth_name: str):
    """The page's first section: what was added, the error of each model, the effects' cards."""
    from identification.report import (
        TEST_FROM_REST,
        TEST_X0_FITTED,
        TRAIN_FROM_REST,
        Card,
        Section,
        Table,
        effect_place,
    )
    from twin.effects import EFFECTS

    return Section(
        heading="What the workbench found",
        verdict="; ".join(f"added {effect_place(s.effect, s.joint)} = {s.value:.4g}" for s in steps if s.effect)
        or "no missing effect found",
        text=[
            f"Hidden in the virtual lab (read only now, from {truth_name}): "
            + ", ".join(f"{k} = {v:g}" for k, v in hidden.items())
        ],
        tables=[
            Table(
                ["step", "model", "file", TEST_FROM_REST, TRAIN_FROM_REST, TEST_X0_FITTED],
                _headline_rows(steps, first, first_x0, fitted),
                caption="the error falls as the missing effects are added",
            )
        ],
        cards=[
            Card(
                f"{effect_place(s.effect, s.joint)}: {s.value:.4g} {EFFECTS[s.effect].unit}",
                [
                    ("Effect", EFFECTS[s.effect].title),
                    ("Physics", EFFECTS[s.effect].physics),
                    ("Signature", EFFECTS[s.effect].signature),
                    ("MJCF", EFFECTS[s.effect].mjcf),
                ],
                highlight=True,
            )
            for s in steps
            if s.effect
        ],
    )


def _control_section(control: dict[str, dict[str, float]], traces: dict[str, Path], replay: dict, final: str):
    """The controllers on the final twin: final errors, peak command, their traces, the replay."""
    from identification.report import Section, Table

    return Section(
        heading="Control on the final twin",
        tables=[
            Table(
                ["controller", "final error theta1 (rad)", "final error theta2 (rad)", "peak |u|"],
                [
                    [n, f"{v['final_error_theta1']:.3g}", f"{v['final_error_theta2']:.3g}", f"{v['peak_abs_u']:.3f}"]
                    for n, v in control.items()
                ],
            )
        ],
        text=[
            f"Replay of lqr.mcap (closed loop on {final}): "
            + ", ".join(f"{k} NRMSE {v['nrmse']:.2e}" for k, v in replay.items())
        ],
        images=[(path, f"{n}: closed-loop theta1, theta2 and command u against time") for n, path in traces.items()],
    )


def format_summary(r: DemoResult) -> str:
    lines = [f"rotpend demo: files in {r.out.resolve()}"]
    lines.append("hidden in the virtual lab: " + ", ".join(f"{k} = {v:g}" for k, v in r.hidden.items()))
    lines.append("found, one after the other:")
    for s in r.steps:
        if s.effect:
            lines.append(
                f"  + {s.effect} on {s.joint} = {s.value:.4g}: mean test NRMSE {s.before:.4f} -> {s.after:.4f}"
            )
        else:
            lines.append(f"  then: {s.verdict}")
            if s.model is not None:
                lines.append(f"  the refitted parameters are kept: mean test NRMSE {s.before:.4f} -> {s.after:.4f}")
    if r.found:
        lines.append("sizes in the final model (every effect refitted with all combinations) vs hidden:")
        for n, j, v in r.found:
            h = r.hidden.get(n)
            rel = f" ({100 * (v / h - 1):+.1f}%)" if h else ""
            lines.append(f"  {n} on {j}: {v:.4g} (hidden {h:g}){rel}" if h else f"  {n} on {j}: {v:.4g} (not hidden)")
    for n, j, scale, mine, true in r.relative:
        lines.append(f"  {n} on {j} relative to {scale} (what angle data fix, the km scale being a prior): "
                     f"{mine:.4g} (hidden {true:.4g}, {100 * (mine / true - 1):+.1f}%)")  # fmt: skip
    lines.append("")
    header = (
        "  "
        + f"{'experiment/signal':<34} {'identified':>10}"
        + "".join(f" {'+' + (s.effect or 'parameters'):>16}" for s in r.steps if s.model is not None)
    )
    lines.append("test NRMSE per experiment (0 is perfect):")
    lines.append(header)
    for name, first, after in r.table:
        if "(test)" in name:
            lines.append(
                "  "
                + f"{name.replace(' (test)', ''):<34} {first:10.4f}"
                + "".join(f" {a:16.4f}" for a in after)
            )
    lines.append("")
    for n, v in r.control.items():
        lines.append(
            f"{n}: final error ({v['final_error_theta1']:.2g}, {v['final_error_theta2']:.2g}) rad, "
            f"peak |u| {v['peak_abs_u']:.2f}; log {r.out / (n + '.mcap')}"
        )
    lines.append(
        "replay of lqr.mcap: " + ", ".join(f"{k} NRMSE {v['nrmse']:.1e}" for k, v in r.replay.items())
    )
    lines.append(f"final model: {r.final}")
    lines.append(f"report: {r.report}")
    lines.append("time: " + ", ".join(f"{k} {v:.0f} s" for k, v in r.seconds.items()))
    return "\n".join(lines)


RESULTS = "results.json"
"""The demo's numbers in its output folder (:func:`results_json`), for scripts/render_report.py."""


def results_json(r: DemoResult) -> str:
    """The summary as JSON: steps, per experiment/signal test and train NRMSE from rest of every
    model (identified first, then each round's), control, replay, times; NaN as null."""

    def num(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    models = ["identified"] + ["+" + (s.effect or "parameters") for s in r.steps if s.model is not None]
    doc = {
        "out": str(r.out),
        "report": str(r.report),
        "final_model": str(r.final),
        "hidden": r.hidden,
        "steps": [
            {
                "effect": s.effect,
                "joint": s.joint,
                "value": s.value,
                "test_nrmse_before": num(s.before),
                "test_nrmse_after": num(s.after),
                "train_nrmse_after": num(s.after_train),
                "test_nrmse_x0_fitted_after": num(s.after_x0),
                "verdict": s.verdict,
            }
            for s in r.steps
        ],
        "models": models,
        "nrmse_from_rest": [
            {"run": name, "nrmse": [num(first), *(num(a) for a in after)]} for name, first, after in r.table
        ],
        "control": r.control,
        "replay": r.replay,
        "seconds": r.seconds,
        "diagnose_phase_seconds": r.phases,
    }
    return json.dumps(doc, indent=2)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help="output folder (default: ./rotpend-demo)"
    )
    parser.add_argument("--seed", type=random_seed, default=0, help="virtual-lab seed (default 0)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr (results and errors only)")


def run(args: argparse.Namespace) -> int:
    if args.out.exists() and not args.out.is_dir():
        raise OptionError(f"--out {args.out}: exists and is not a folder")
    _say(f"rotpend demo: writing to {args.out} (default ./rotpend-demo)", quiet=args.quiet)
    r = run_demo(args.out, seed=args.seed, quiet=args.quiet)
    if args.json:
        print(results_json(r))
    else:
        print(format_summary(r))
    return 0
