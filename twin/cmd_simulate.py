"""``rotpend simulate``: a headless run from a keyframe or state with a chosen input."""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from pathlib import Path

import mujoco
import numpy as np

from twin.cli import finite_float
from twin.errors import ModelError, OptionError
from twin.files import atomic_write
from twin.model import JOINTS, Twin
from twin.signals import SIGNALS, read_input_csv, time_grid
from twin.simulate import Trajectory, simulate


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", type=Path, default=None, help="MJCF file (default: model/rotpend.xml)")
    start = p.add_mutually_exclusive_group()
    start.add_argument(
        "--keyframe", default=None,
        help=f"start at this keyframe of the model (default: {DEFAULT_KEYFRAME}; on a model without it, qpos0)",
    )
    start.add_argument(
        "--initial",
        type=finite_float,
        nargs=2,
        metavar=("THETA1", "THETA2"),
        help="start at these angles (rad), at rest",
    )
    p.add_argument(
        "--offset",
        type=finite_float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("D1", "D2"),
        help="add to the start angles (rad)",
    )
    p.add_argument("--input", default="step", help=f"one of {', '.join(SIGNALS)}, or a CSV file with t,u")
    p.add_argument("--amplitude", type=finite_float, default=0.3, help="input amplitude (normalized command)")
    p.add_argument("--frequency", type=finite_float, default=1.0, help="sine / waveform frequency, chirp end (Hz)")
    p.add_argument("--duration", type=finite_float, default=5.0, help="seconds (ignored with a CSV input)")
    p.add_argument("--out", type=Path, required=True, help="output file: .csv, or .mcap")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")


DEFAULT_KEYFRAME = "down_down"


def _initial_angles(twin: Twin, args: argparse.Namespace) -> np.ndarray:
    """Start angles: --initial, else the keyframe asked for, else DEFAULT_KEYFRAME, else qpos0 (the
    model's zero pose, said on stderr); plus --offset. A keyframe the model lacks is an error that
    lists the ones it has."""
    if args.initial is not None:
        return np.asarray(args.initial, dtype=float) + np.asarray(args.offset)
    model = twin.model
    name = args.keyframe if args.keyframe is not None else DEFAULT_KEYFRAME
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, name)
    data = mujoco.MjData(model)
    if key >= 0:
        mujoco.mj_resetDataKeyframe(model, data, key)
    elif args.keyframe is not None:
        keys = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_KEY, k) or f"#{k}" for k in range(model.nkey)]
        raise ModelError(f"model {twin.source}: no keyframe {name!r}; its keyframes: {', '.join(keys) or 'none'}")
    else:
        print(f"rotpend simulate: model {twin.source} has no keyframe {name!r}: starting from qpos0", file=sys.stderr)
    mujoco.mj_forward(model, data)
    return twin.outputs(data) + np.asarray(args.offset)


def _command(args: argparse.Namespace) -> np.ndarray:
    candidate = Path(args.input)
    if args.input not in SIGNALS:
        if candidate.suffix.lower() != ".csv":
            raise OptionError(f"--input {args.input!r}: expected one of {', '.join(SIGNALS)} or a .csv file")
        t, u = read_input_csv(candidate)
        return u
    t = time_grid(args.duration)
    kwargs: dict[str, float] = {"amplitude": args.amplitude}
    if args.input in ("sine", "waveform", "sine_ramp"):
        kwargs["frequency"] = args.frequency
    elif args.input == "chirp":
        kwargs["f1"] = args.frequency if args.frequency > 0.2 else 5.0
    return SIGNALS[args.input](t, **kwargs)


def motor_range(twin: Twin) -> tuple[float, float] | None:
    """The actuator's ctrlrange as MuJoCo clamps the command to it; None if the model has no motor,
    does not limit its control or disables the clamp."""
    model = twin.model
    if not twin.has_motor or model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL:
        return None
    aid = twin.actuator_id
    if not model.actuator_ctrllimited[aid]:
        return None
    lo, hi = model.actuator_ctrlrange[aid]
    return float(lo), float(hi)


def applied_command(twin: Twin, u: np.ndarray) -> np.ndarray:
    """The command the motor gets: ``u`` clipped to :func:`motor_range`. When any sample is clipped,
    one stderr line says how many and the largest |u| asked for."""
    limits = motor_range(twin)
    if limits is None:
        return u
    applied = np.clip(u, *limits)
    clipped = int(np.count_nonzero(applied != u))
    if clipped:
        print(f"rotpend simulate: warning: {clipped} of {len(u)} input samples are outside the motor's range "
              f"[{limits[0]:g}, {limits[1]:g}] (max |u| = {float(np.max(np.abs(u))):g}); they are clipped, "
              "and the output holds the clipped u", file=sys.stderr)
    return applied


def write_csv(path: Path, trajectory: Trajectory, joints: tuple[str, ...] = JOINTS) -> None:
    """Write t,u,<joint 1>,<joint 2> (the dataset convention: t,u,theta1,theta2 on the shipped model), atomically."""
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(["t", "u", *joints])
    for t, u, (q1, q2) in zip(trajectory.t, trajectory.u, trajectory.y, strict=True):
        writer.writerow([f"{t:.6f}", f"{u:.9g}", f"{q1:.12g}", f"{q2:.12g}"])
    atomic_write(path, text.getvalue())


def run(args: argparse.Namespace) -> int:
    twin = Twin.from_file(args.model)
    suffix = args.out.suffix.lower()
    if suffix not in (".csv", ".mcap"):
        raise OptionError(f"--out {args.out}: expected a .csv or .mcap file")
    if not args.out.parent.exists():
        raise OptionError(f"--out {args.out}: folder {args.out.parent} does not exist")
    if len(twin.joints) != 2:
        raise ModelError(f"model {args.model}: simulate runs a rig of two hinges, this one has {len(twin.joints)} "
                         f"({', '.join(twin.joints)})")
    theta = _initial_angles(twin, args)
    u = applied_command(twin, _command(args))
    trajectory = simulate(twin, np.array([0.0, 0.0, theta[0], theta[1], 0.0]), u)
    if suffix == ".csv":
        write_csv(args.out, trajectory, twin.joints)
    else:
        from twin.logging import write_trajectory_mcap

        write_trajectory_mcap(args.out, trajectory, model_path=args.model)
    summary = {
        "out": str(args.out),
        "samples": len(trajectory.t),
        "duration_s": float(trajectory.t[-1]),
        "final_theta": trajectory.y[-1].tolist(),
        "peak_abs_u": float(np.max(np.abs(u))),
    }
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        print()
    else:
        print(
            f"wrote {summary['samples']} samples ({summary['duration_s']:.3f} s) to {args.out}; "
            f"final theta = ({summary['final_theta'][0]:.4f}, {summary['final_theta'][1]:.4f}) rad"
        )
    return 0
