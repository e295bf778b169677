"""The ``rotpend`` command line: one console entry point, one subcommand per job.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
this file only wires them up and turns bad input (twin.errors.InputError, OSError) into one-line
messages with exit code 2; any other exception is a bug and shows its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from collections.abc import Sequence

from twin.errors import InputError, one_line
from twin.reproducible import one_blas_thread, pin_kernels

# name -> (module, one-line help). Only the chosen command's module is imported (build_parser), so
# `rotpend --help` does not load scipy, mujoco and matplotlib for eleven commands.
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("twin.cmd_simulate", "run the twin headless and write t,u,theta1,theta2 (CSV or MCAP)"),
    "crosscheck": ("twin.crosscheck", "check MuJoCo against the analytic Lagrangian model"),
    "control": ("twin.cmd_control", "run LQR / PID / cascaded PID in a 5 ms loop against the twin"),
    "replay": ("twin.replay", "re-simulate an MCAP log open or closed loop and compare"),
    "lab": ("identification.lab", "write a virtual-lab dataset from a plant with hidden effects"),
    "identify": ("identification.cmd_identify", "staged white-box identification of the MJCF from a dataset"),
    "arx": ("identification.arx", "black-box ARX model of the closed-loop record"),
    "compare": ("identification.compare", "simulate a dataset on a model: NRMSE / fit%% tables and plots"),
    "diagnose": ("identification.diagnose", "find where the model fails and which effect is missing"),
    "add-effect": (
        "identification.add_effect",
        "add a physical effect to the MJCF, refit, show the error fall",
    ),
    "improve": ("identification.improve", "add the missing effects round by round, refitting everything"),
    "demo": ("identification.demo", "the whole workflow end to end on the built-in defaults"),
}

EXIT_BAD_INPUT = 2


def finite_float(text: str) -> float:
    """argparse type: a finite number (nan and inf are refused as argparse refuses any bad value)."""
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number")
    return value


def random_seed(text: str) -> int:
    """argparse type: a random seed, an integer >= 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: a seed must be an integer >= 0")
    return value


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``command``'s arguments are added (None: every command's)."""
    parser = argparse.ArgumentParser(
        prog="rotpend",
        description="MuJoCo twin of the rotational double pendulum: simulate, identify, diagnose, control.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text.replace("%%", "%"))
        p.set_defaults(_module=module_name)
        if command is not None and name != command:
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name != module_name:
                raise
            p.set_defaults(_missing=True)
            continue
        module.add_arguments(p)
    return parser


def _command_of(argv: Sequence[str]) -> str:
    """The subcommand named in ``argv`` ("" if none: the parser then reports it)."""
    return next((a for a in argv if not a.startswith("-")), "")


def main(argv: Sequence[str] | None = None) -> int:
    pin_kernels()  # before numpy loads: the same BLAS and SIMD kernels on every CPU (twin.reproducible)
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    if getattr(args, "_missing", False):
        print(f"rotpend {args.command}: not available in this build", file=sys.stderr)
        return EXIT_BAD_INPUT
    module = importlib.import_module(args._module)
    try:
        with one_blas_thread():
            return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print(f"rotpend {args.command}: interrupted", file=sys.stderr)
        return 130
    except (InputError, OSError) as err:
        print(f"rotpend {args.command}: error: {one_line(err) or type(err).__name__}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
