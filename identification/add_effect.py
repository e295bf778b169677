"""``rotpend add-effect NAME [--joint J] [--value V] --model M --data DATA --out M2.xml``.

Writes the model with the effect (native MJCF where MuJoCo has one, see twin.effects), refits its
size with every parameter of the rig and every effect already in the model, MAP on the train
windows as ``diagnose`` refits a candidate (identification.diagnosis.search restricted to this one
candidate, so its likelihood-ratio test is printed too), and shows whether the error fell: the test NRMSE of the model before and after
(identification.compare.held_out_nrmse, the number compare and diagnose print), a before/after
table per experiment and signal and, with ``--report``, before/after plots. An error that rose
is said so, and the command exits with status :data:`EXIT_ROSE`. The new MJCF loads in plain ``mujoco``; effects that live in the
sensor or the command (dead zone, offset, dead band) are stored as documented custom numerics.
``rotpend crosscheck`` compares against the analytic Lagrangian model, which has none of these
effects: with an effect added it reports the difference the effect makes, not an error.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path

import mujoco

from identification.compare import (
    Comparison,
    HeldOutNRMSE,
    compare,
    format_table,
    held_out_from,
    open_loop,
    split_mean,
)
from identification.diagnosis.candidate import Candidate
from identification.diagnosis.select import Decision
from identification.experiments import Experiment
from twin.effects import EFFECTS, add_effect, effect_value
from twin.errors import DatasetError, ModelError, OptionError
from twin.parameters import save_model
from twin.progress import say

EXIT_ROSE = 3
"""Exit status of ``rotpend add-effect`` when the test NRMSE rose (0: it fell or stayed)."""


class Outcome(Enum):
    """What adding the effect did to the test NRMSE (identification.compare.HeldOutNRMSE)."""

    FELL = "fell"
    ROSE = "rose"
    UNCHANGED = "unchanged"


def outcome(before: float, after: float) -> Outcome:
    """FELL when ``after`` < ``before``, ROSE when above (or the after model diverged), else UNCHANGED."""
    if math.isfinite(before) and not math.isfinite(after):
        return Outcome.ROSE
    if after < before:
        return Outcome.FELL
    return Outcome.ROSE if after > before else Outcome.UNCHANGED


@dataclass(frozen=True)
class AddedEffect:
    """The effect added: size (its unit) and standard error, refitted interacting parameters, the
    new spec, the comparisons before and after on every experiment, and the test NRMSE before and
    after (None where the comparisons were not made from fitted initial states)."""

    effect: str
    joint: str
    value: float
    stderr: float
    parameters: dict[str, float]
    spec: mujoco.MjSpec = field(repr=False)
    before: Comparison = field(repr=False)
    after: Comparison = field(repr=False)
    test_before: HeldOutNRMSE | None = None
    test_after: HeldOutNRMSE | None = None
    decision: Decision | None = None  # the search's decision on this one candidate (None: no refit)

    @property
    def outcome(self) -> Outcome | None:
        if self.test_before is None or self.test_after is None:
            return None
        return outcome(self.test_before.nrmse, self.test_after.nrmse)

    def as_dict(self) -> dict[str, object]:
        rows = []
        for s in self.before.scores:
            a = self.after.score(s.experiment, s.signal)
            rows.append(
                {
                    "experiment": s.experiment,
                    "split": s.split,
                    "signal": s.signal,
                    "nrmse_before": _num(s.nrmse),
                    "nrmse_after": _num(a.nrmse),
                    "fit_percent_before": _num(s.fit_percent),
                    "fit_percent_after": _num(a.fit_percent),
                }
            )
        return {
            "effect": self.effect,
            "joint": self.joint,
            "value": self.value,
            "unit": EFFECTS[self.effect].unit,
            "stderr": _num(self.stderr),
            "parameters": self.parameters,
            "table": rows,
            "test_nrmse": {
                "before": self.test_before.as_dict() if self.test_before else None,
                "after": self.test_after.as_dict() if self.test_after else None,
            },
            "outcome": self.outcome.value if self.outcome else None,
            "mean_nrmse": {
                split: {
                    "before": _num(split_mean(self.before, split)[1]),
                    "after": _num(split_mean(self.after, split)[1]),
                }
                for split in ("train", "test")
            },
        }


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _place(spec: mujoco.MjSpec, name: str, joint: str | None) -> str:
    """Where effect ``name`` goes on ``spec``: ``joint`` or the effect's default place, checked to
    be one of its places and free of it."""
    if name not in EFFECTS:
        raise ModelError(f"unknown effect {name!r}: known are {', '.join(EFFECTS)}")
    card = EFFECTS[name]
    where = joint or card.default_on(spec)
    if where not in card.joints_on(spec):
        raise ModelError(f"effect {name} cannot go on {where!r}: on this model it goes on {', '.join(card.joints_on(spec))}")
    if effect_value(spec, name, joint=where) != 0:
        raise ModelError(
            f"effect {name} on {where} is already in the model (size {effect_value(spec, name, joint=where)})"
        )
    return where


def _check_inputs(experiments: Sequence[Experiment], *, refit: bool, value: float | None) -> None:
    """The options and runs :func:`add_and_refit` needs: a value without a refit, open-loop train
    and test runs."""
    if not refit and value is None:
        raise OptionError("add-effect: --no-refit needs --value")
    if not [e for e in open_loop(experiments) if e.split == "test"]:
        raise DatasetError("add-effect: the dataset has no open-loop test runs to score the effect on (dataset split)")
    if not [e for e in open_loop(experiments) if e.split == "train"]:
        raise DatasetError("add-effect: the dataset has no open-loop train runs to refit on")


def add_and_refit(
    spec: mujoco.MjSpec,
    experiments: Sequence[Experiment],
    name: str,
    *,
    joint: str | None = None,
    value: float | None = None,
    refit: bool = True,
    max_nfev: int = 8,
    nthread: int = 2,
    before: Comparison | None = None,
    reference: mujoco.MjSpec | None = None,
    quiet: bool = True,
) -> AddedEffect:
    """Add effect ``name`` on ``joint`` to a copy of ``spec``; with ``refit``, refit it with every
    parameter (the search of identification.diagnosis.search on this one candidate, priors centred
    on ``reference``, default ``spec``; ``value`` if given is the refit's start instead of the
    score test's size), else write ``value`` as is. ``before`` reuses a comparison of ``spec``
    (``initial="estimate"``). Before and after are scored alike, every run from initial states
    fitted to it, the test NRMSE by identification.compare.held_out_from.
    """
    where = _place(spec, name, joint)
    experiments = tuple(experiments)
    _check_inputs(experiments, refit=refit, value=value)
    if before is None:
        before = compare(spec, experiments, model_name="before", initial="estimate", nthread=nthread)
    if not refit:
        new = spec.copy()
        add_effect(new, name, value, joint=where)
        return _added(name, where, float(value), float("nan"), {}, new, before, experiments, nthread)
    from identification.diagnosis.search import search

    found = search(spec, experiments, reference=reference, candidates=[Candidate.on(spec, name, where)],
                   max_nfev=max_nfev, quiet=quiet, start_sizes={f"{name}@{where}": value} if value else None)  # fmt: skip
    result = found.refits[0]
    added = _added(name, where, result.value, result.stderr, dict(result.parameters), result.spec, before,
                   experiments, nthread)  # fmt: skip
    return replace(added, decision=found.decision)


def _added(name: str, where: str, value: float, stderr: float, parameters: dict[str, float], new: mujoco.MjSpec,
           before: Comparison, experiments: Sequence[Experiment], nthread: int) -> AddedEffect:  # fmt: skip
    after = compare(new, experiments, model_name="after", initial="estimate", nthread=nthread)
    return AddedEffect(name, where, value, stderr, parameters, new, before, after,
                       held_out_from(before), held_out_from(after))  # fmt: skip


# -- CLI ------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", help=f"effect: {', '.join(EFFECTS)}")
    parser.add_argument("--joint", help="joint (or actuator) to put it on (default: the effect's default)")
    parser.add_argument(
        "--value", type=float, help="size in the effect's unit: the refit's start (default: a grid)"
    )
    parser.add_argument("--no-refit", action="store_true", help="write --value as is, do not refit")
    parser.add_argument("--priors", metavar="MJCF", help="model whose values centre the priors (default: --model)")
    parser.add_argument("--model", required=True, help="MJCF model to extend")
    parser.add_argument("--data", required=True, help="dataset folder (dataset.toml) to refit on")
    parser.add_argument("--out", required=True, help="MJCF to write (the model with the effect)")
    parser.add_argument("--json", action="store_true", help="print the before/after table as JSON")
    parser.add_argument("--report", metavar="DIR", help="write before/after plots and an HTML page to DIR")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr (results and errors only)")
    parser.epilog = f"exit status {EXIT_ROSE}: the test NRMSE rose (the model is still written to --out)"


def run(args: argparse.Namespace) -> int:
    from identification.compare import load_inputs

    if args.name not in EFFECTS:
        raise OptionError(f"unknown effect {args.name!r}: known are {', '.join(EFFECTS)}")
    if args.value is not None and not math.isfinite(args.value):
        raise OptionError(f"--value {args.value}: must be finite")
    out = Path(args.out)
    if not out.parent.is_dir():
        raise OptionError(f"--out {out}: folder {out.parent} does not exist")
    from twin.model import load_spec

    spec, experiments = load_inputs(args.data, args.model)
    reference = load_spec(args.priors) if args.priors else None
    card = EFFECTS[args.name]
    where = args.joint or card.default_on(spec)
    if where not in card.joints_on(spec):  # before any work: the place is part of the input
        raise ModelError(f"effect {args.name} cannot go on {where!r}: on this model it goes on {', '.join(card.joints_on(spec))}")
    if args.no_refit:
        say(f"adding {args.name} of size {args.value} as given (no refit) ...", quiet=args.quiet)
    else:
        say(f"adding {args.name} and refitting on the train runs ...", quiet=args.quiet)
    added = add_and_refit(spec, experiments, args.name, joint=where, value=args.value,
                          refit=not args.no_refit, reference=reference, quiet=args.quiet)  # fmt: skip
    save_model(added.spec, out)
    mujoco.MjModel.from_xml_path(str(out))  # the written file loads in plain mujoco
    if args.report:
        print(f"report: {_write_report(Path(args.report), added)}", file=sys.stderr)
    if args.json:
        print(json.dumps(added.as_dict(), indent=2))
    else:
        print(_headline(added))
        if added.decision is not None:
            print(_test_line(added))
        print(format_table(added.before, other=added.after))
        print(f"wrote {out}")
        print("note: rotpend crosscheck compares with the analytic model, which lacks this effect")
    return EXIT_ROSE if added.outcome is Outcome.ROSE else 0


def _write_report(folder: Path, added: AddedEffect) -> Path:
    """The before/after page of ``added`` in ``folder`` (created), its plots beside it."""
    from identification.compare import comparison_section
    from identification.plots import plot_before_after
    from identification.report import Section, write_report

    folder.mkdir(parents=True, exist_ok=True)
    images = plot_before_after(added.before, added.after, folder)
    return write_report(
        folder / "add_effect.html",
        title=f"rotpend add-effect {added.effect}",
        sections=[
            Section(heading="Before and after", text=[_headline(added)], images=images),
            comparison_section(added.after, heading="After: model with the effect"),
        ],
    )


def _headline(added: AddedEffect) -> str:
    card = EFFECTS[added.effect]
    ci = f" +- {1.96 * added.stderr:.2g}" if math.isfinite(added.stderr) else ""
    params = ", ".join(f"{k} = {v:.4g}" for k, v in added.parameters.items())
    return (
        f"{card.title} on {added.joint}: {added.value:.4g}{ci} {card.unit}"
        + (f" (refitted with {params})" if params else "")
        + "; "
        + _change(added)
    )


def _test_line(added: AddedEffect) -> str:
    """The likelihood-ratio test of the added effect against the model without it."""
    d = added.decision
    need = "the data need it" if d.missing else "the data do not need it"  # type: ignore[union-attr]
    return f"likelihood-ratio test against the model without it: LR {d.statistic:.1f}, critical {d.threshold:.1f}: {need}"  # type: ignore[union-attr]


def _change(added: AddedEffect) -> str:
    """``test NRMSE, x0 fitted 0.0621 -> 0.0704 (rose 13%): the effect does not explain the error``."""
    if added.test_before is None or added.test_after is None:
        b, a = added.before.mean_nrmse("test"), added.after.mean_nrmse("test")
        return f"mean test NRMSE {b:.4f} -> {a:.4f}"
    b, a = added.test_before.nrmse, added.test_after.nrmse
    text = f"{added.test_before.label} {b:.4f} -> {a:.4f}"
    how = added.outcome
    if how is Outcome.UNCHANGED:
        return text + " (unchanged): the effect does not explain the error"
    if how is Outcome.ROSE:
        rise = f"rose {100 * (a / b - 1):.0f}%" if math.isfinite(a) and b > 0 else "rose: the model diverged"
        return text + f" ({rise}): the effect does not explain the error"
    ratio = f", {b / a:.1f}x lower" if a > 0 else ""
    return text + f" (fell {100 * (1 - a / b):.0f}%{ratio})"
