"""``rotpend identify DATA [--model M] --out FITTED.xml``: the staged identification of a model in
the rotpend form (identification.staged), the MAP fit of any other rig's (identification.rig_identify)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import mujoco

from identification.experiments import Experiment
from identification.identify_output import annotated_xml, format_result, result_dict
from identification.rig_identify import format_rig_result, identify_rig, rig_result_dict, rig_xml
from identification.rig_parameters import in_rotpend_form
from identification.stage_fit import MAX_NFEV
from identification.staged import START_TABLES, STARTS, identify, start_parameters
from twin.errors import OptionError
from twin.files import atomic_write
from twin.model import load_spec


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="dataset folder (dataset.toml + runs)")
    parser.add_argument("--model", type=Path, default=None, help="MJCF to tune (default: the shipped twin)")
    parser.add_argument("--out", type=Path, required=True, help="fitted MJCF to write")
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    parser.add_argument("--start", default="model", help=f"start values: {', '.join(STARTS)} (default model)")
    parser.add_argument("--reference", default="km", help="combination held at the model's value (default km)")
    parser.add_argument("--no-polish", action="store_true", help="skip the joint polish of all combinations")
    parser.add_argument("--max-iterations", type=int, default=MAX_NFEV, help="per stage (default %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr (results and errors only)")


def _load(path: Path, spec: mujoco.MjSpec) -> list[Experiment]:
    from identification.dataset import load_dataset

    return list(load_dataset(path, model_spec=spec).experiments)


def shipped_rig(spec: mujoco.MjSpec) -> bool:
    """Whether ``spec`` describes the shipped rig, whose values (the shipped model's, the seed's
    tables) can start a fit of it: it has every body, joint and actuator of the shipped model by
    name (effects may add their own, as backlash adds a rotor hinge)."""
    from twin.model import load_spec

    def rig(s: mujoco.MjSpec) -> set[tuple[str, str]]:
        return {(kind, x.name) for kind, xs in (("body", s.bodies), ("joint", s.joints), ("actuator", s.actuators))
                for x in xs}  # fmt: skip

    return rig(load_spec()) <= rig(spec)


def run(args: argparse.Namespace) -> int:
    if args.max_iterations < 1:
        raise OptionError(f"--max-iterations {args.max_iterations}: must be >= 1")
    if args.start not in STARTS:
        raise OptionError(f"--start {args.start!r}: not one of {', '.join(STARTS)}")
    if args.out.suffix.lower() != ".xml":
        raise OptionError(f"--out {args.out}: the fitted model must be an .xml file")
    spec = load_spec(args.model)
    if args.start in START_TABLES and not shipped_rig(spec):
        raise OptionError(f"--start {args.start}: the shipped rig's values do not apply to {args.model}")
    experiments = _load(args.data, spec)
    if not in_rotpend_form(spec):
        if args.start != "model":
            raise OptionError(f"--start {args.start}: the seed's tables are the rotpend's; this model starts from its own values")
        result = identify_rig(spec, experiments, max_nfev=args.max_iterations, quiet=args.quiet)
        atomic_write(args.out, rig_xml(result, str(args.data)))
        print(json.dumps(rig_result_dict(result), indent=2) if args.json else format_rig_result(result))
    else:
        result = identify(spec, experiments, start=start_parameters(args.start, spec), reference=args.reference,
                          polish=not args.no_polish, max_nfev=args.max_iterations, quiet=args.quiet)  # fmt: skip
        atomic_write(args.out, annotated_xml(result, str(args.data)))
        if args.json:
            print(json.dumps(result_dict(result), indent=2))
        else:
            print(format_result(result))
    print(f"identify: wrote {args.out}" + (" (best model so far: interrupted)" if result.interrupted else ""),
          file=sys.stderr)  # fmt: skip
    return 130 if result.interrupted else 0
