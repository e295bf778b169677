"""``rotpend improve DATA --model M --out DIR``: add the missing effects one round at a time.

Runs identification.diagnosis.improve: each round diagnoses the model, adds the accepted effect,
refits every parameter and effect together, re-tests the earlier effects, and writes the round's
MJCF into ``--out``; it ends when a round's decision is not ``effect_missing``. The output lists
each round's decision and the test NRMSE (x0 fitted) of each round's model; ``--report`` writes
one HTML page with the error falling round by round. Ctrl-C keeps the finished rounds.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import mujoco

from identification.diagnosis.improve import Improvement, Round
from identification.diagnosis.select import decision_dict
from identification.diagnosis.text import describe, implausible_note, shape_note
from twin.errors import OptionError

EXIT_INTERRUPTED = 130


@dataclass(frozen=True)
class RoundLine:
    """What a round shows: its decision, the model it wrote, the test NRMSE (x0 fitted, whole
    test runs) of the model under test and of the model written (NaN if none)."""

    index: int
    text: str
    model: str
    before: float
    after: float
    removed: tuple[str, ...]
    simplified: tuple[tuple[str, str], ...] = ()  # (general, simpler) labels "effect@place"


def round_lines(result: Improvement, spec: mujoco.MjSpec, experiments) -> list[RoundLine]:
    """The rounds' lines, each model scored by identification.compare.held_out_nrmse."""
    from identification.compare import held_out_nrmse

    before = held_out_nrmse(spec, experiments).nrmse
    out = []
    for r in result.rounds:
        after = held_out_nrmse(r.joint.spec, experiments).nrmse if r.joint is not None else math.nan
        note = " ".join(n for n in (implausible_note(r.decision), shape_note(r.shapes)) if n)
        out.append(RoundLine(r.index, describe(r.decision) + (f" {note}" if note else ""),
                             str(r.model) if r.model else "", before, after,
                             tuple(f"{n}@{j}" for n, j in r.removed),
                             tuple((f"{g}@{j}", f"{n}@{j}") for g, n, j in r.simplified)))  # fmt: skip
        before = after if r.joint is not None else before
    return out


def round_dict(r: Round, line: RoundLine) -> dict[str, object]:
    d = r.decision
    num = lambda x: float(x) if math.isfinite(x) else None  # noqa: E731
    return {
        "round": r.index,
        "decision": decision_dict(d),
        "screens": [{"candidate": s.candidate.label, "statistic": num(s.statistic), "size": num(s.size)}
                    for s in r.search.screens],
        "refits": [{"candidate": f.label, "size": num(f.value), "stderr": num(f.stderr),
                    "train_mse_over_noise": num(f.train.mse), "test_mse_over_noise": num(f.test_mse)}
                   for f in r.search.refits],
        "effects": [{"effect": n, "joint": j, "size": v} for n, j, v in (r.joint.effects if r.joint else ())],
        "shapes": [{"shape": f.label, "value": f.value, "statistic": num(f.statistic), "kept": f.kept,
                    "timestep": f.timestep, "on_bound": f.on_bound} for f in r.shapes],
        "removed": list(line.removed),
        "simplified": [{"general": g, "simpler": n} for g, n in line.simplified],
        "model": line.model or None,
        "test_nrmse_before": num(line.before),
        "test_nrmse_after": num(line.after),
        "seconds": r.search.seconds,
        "phase_seconds": r.phase_seconds,
    }  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", help="dataset folder (dataset.toml)")
    parser.add_argument("--model", required=True, help="MJCF model to improve")
    parser.add_argument("--out", required=True, help="folder for each round's MJCF (created)")
    parser.add_argument("--max-effects", type=int, default=3, help="effects to add at most (default 3)")
    parser.add_argument("--priors", metavar="MJCF", help="model whose values centre the priors (default: --model)")
    parser.add_argument("--effects", help="comma-separated effect names to try (default: the whole library)")
    parser.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    parser.add_argument("--scheduler", metavar="ADDRESS", help="run the refits on a Dask scheduler (pip install -e \".[dask]\")")
    parser.add_argument("--shapes", action="store_true",
                        help="fit each accepted effect's shape too (a backlash's rotor inertia, a static friction's "
                        "Stribeck velocity and bristle deflection; at a finer timestep if one needs it; two to "
                        "four more refits a shape)")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the rounds as JSON")
    parser.add_argument("--report", metavar="DIR", help="write an HTML report with the error by round to DIR")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr (results and errors only)")


def run(args: argparse.Namespace) -> int:
    from identification.compare import load_inputs
    from identification.diagnosis.executor import executor_for
    from identification.diagnosis.improve import improve
    from twin.model import load_spec

    if args.max_effects < 0:
        raise OptionError(f"--max-effects {args.max_effects}: must be >= 0")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise OptionError(f"--out {out}: exists and is not a folder")
    from identification.diagnosis.candidate import parse_effects

    effects = parse_effects(args.effects)  # before any work: the option is part of the input
    spec, experiments = load_inputs(args.data, args.model)
    reference = load_spec(args.priors) if args.priors else spec
    with executor_for(workers=args.workers, scheduler=args.scheduler) as ex:
        result = improve(spec, experiments, out=out, reference=reference, effects=effects,
                         max_effects=args.max_effects, executor=ex, quiet=args.quiet, shapes=args.shapes)  # fmt: skip
    lines = round_lines(result, spec, experiments)
    if args.report:
        page = write_improve_report(Path(args.report), result, lines, model=args.model)
        print(f"report: {page}", file=sys.stderr)
    if args.json:
        print(json.dumps({"rounds": [round_dict(r, ln) for r, ln in zip(result.rounds, lines, strict=True)],
                          "final": str(result.final) if result.final else None,
                          "interrupted": result.interrupted}, indent=2))  # fmt: skip
    else:
        print("\n".join(format_lines(lines, result)))
    return EXIT_INTERRUPTED if result.interrupted else 0


def format_lines(lines: list[RoundLine], result: Improvement) -> list[str]:
    from identification.report import TEST_X0_FITTED

    out = []
    for ln in lines:
        out.append(f"round {ln.index}: {ln.text}")
        if ln.model:
            out.append(f"  {TEST_X0_FITTED} {ln.before:.4f} -> {ln.after:.4f}; wrote {ln.model}")
        if ln.removed:
            out.append(f"  the backward step removed {', '.join(ln.removed)}: the later effects explain it")
        for general, simpler in ln.simplified:
            out.append(f"  the backward step replaced {general} by {simpler}: the test no longer prefers the general one")
    if result.interrupted:
        out.append("interrupted: the finished rounds' models are kept")
    out.append(f"final model: {result.final}" if result.final else "no effect added: the model is unchanged")
    return out


def write_improve_report(folder: Path, result: Improvement, lines: list[RoundLine], *, model: str) -> Path:
    from identification.plots import plot_rounds
    from identification.report import TEST_X0_FITTED, Section, Table, write_report

    folder.mkdir(parents=True, exist_ok=True)
    values = [lines[0].before] + [ln.after for ln in lines if ln.model] if lines else []
    labels = ["input"] + [Path(ln.model).stem for ln in lines if ln.model] if lines else []
    images = [(plot_rounds(labels, values, folder / "improve_rounds.png", ylabel=TEST_X0_FITTED),
               "the test error of each round's model")] if values else []  # fmt: skip
    rows = [[str(ln.index), ln.text, f"{ln.before:.4f}", f"{ln.after:.4f}" if ln.model else "-", ln.model or "-"]
            for ln in lines]  # fmt: skip
    section = Section(heading="Rounds", images=images,
                      tables=[Table(["round", "decision", f"{TEST_X0_FITTED} before", "after", "model"], rows)])  # fmt: skip
    return write_report(folder / "improve.html", title=f"rotpend improve: {Path(model).name}", sections=[section])
