"""``rotpend control {lqr,pid,cascade}``: a closed-loop run against the twin, with an optional MCAP log.

Also home of :func:`disturbance_figures`, the seed Table 5 measures: normalized overshoot (peak
excursion past the final value on the far side of the first peak, over the first peak) and 2%
settling time normalized by the uncontrolled settling time for the same disturbance.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from twin.cli import finite_float, random_seed
from twin.controllers import CONTROLLERS, controller_equilibrium, make_controller
from twin.errors import ControllerError, OptionError
from twin.loop import SENSOR_MODES, Disturbance, LoopResult, parse_disturbance, run_loop
from twin.model import ACTUATOR, DEFAULT_MODEL, EQUILIBRIA, JOINTS, Twin, load_spec

REFERENCE_DURATION = 150.0  # s: the uncontrolled link-2 swing decays at 0.044 1/s, 2% after ~90 s


@dataclass(frozen=True)
class Response:
    """Overshoot (fraction of the first peak) and 2% settling time (s, from t0) of one signal."""

    peak: float
    overshoot: float
    settling: float


def response(t: np.ndarray, s: np.ndarray, *, t0: float, band: float = 0.02) -> Response:
    """Table 5 measures of signal s (N,) after a disturbance at t0; the final value is the last 1 s mean."""
    after = t >= t0 - 1e-12
    tt, ss = t[after], s[after]
    final = float(np.mean(ss[tt >= tt[-1] - 1.0]))
    dev = ss - final
    i_peak = int(np.argmax(np.abs(dev)))
    peak = float(abs(dev[i_peak]))
    if peak == 0:
        return Response(0.0, 0.0, 0.0)
    sign = math.copysign(1.0, dev[i_peak])
    overshoot = max(0.0, float(np.max(-sign * dev[i_peak:]))) / peak
    outside = np.nonzero(np.abs(dev) > band * peak)[0]
    settling = float(tt[outside[-1]] - t0) if len(outside) else 0.0
    return Response(peak, overshoot, settling)


def disturbance_figures(
    twin: Twin, name: str, *, disturbances: tuple[Disturbance, ...], duration: float, x0: np.ndarray,
    settings: dict[str, object] | None = None, spec: object = None,
) -> dict[str, dict[str, float]]:
    """Table 5 for controller ``name``: per angle, overshoot % and settling % of the uncontrolled one."""
    t0 = min(d.t0 for d in disturbances)
    controlled = run_loop(twin, make_controller(name, spec, **(settings or {})), x0=x0, duration=duration,
                          disturbances=disturbances)
    free = run_loop(twin, make_controller("none"), x0=x0, duration=max(duration, REFERENCE_DURATION),
                    disturbances=disturbances)
    out: dict[str, dict[str, float]] = {}
    settled_by = float(free.t[-1]) - 1.0  # the last second is the final-value window
    for i, joint in enumerate(twin.joints):
        c = response(controlled.t, controlled.theta[:, i], t0=t0)
        f = response(free.t, free.theta[:, i], t0=t0)
        if f.settling >= settled_by - t0:  # never settled (e.g. a step that spins link 1): no reference
            f = Response(f.peak, f.overshoot, math.nan)
        out[joint] = {
            "peak_rad": c.peak,
            "overshoot_pct": 100 * c.overshoot,
            "settling_s": c.settling,
            "uncontrolled_settling_s": f.settling,
            "settling_pct": 100 * c.settling / f.settling if f.settling > 0 else math.nan,  # NaN stays NaN
        }
    return out


def _settings(pairs: list[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise OptionError(f"--set {pair!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except ValueError:
            raise OptionError(f"--set {pair!r}: VALUE must be a number or a JSON list") from None
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("controller", help=f"one of {', '.join(CONTROLLERS)}")
    p.add_argument("--model", type=Path, default=None, help="MJCF file (default: model/rotpend.xml)")
    p.add_argument("--duration", type=float, default=5.0, help="seconds (default 5)")
    p.add_argument("--initial", type=finite_float, nargs=2, metavar=("THETA1", "THETA2"),
                   help="start angles, rad, at rest (default: equilibrium, +0.1 rad on theta1 for lqr)")
    p.add_argument("--disturbance", action="append", default=[], metavar="SPEC",
                   help="impulse:T0:J[:JOINT] (N m s, theta2 default) or step:T0:A (added to u); repeatable")
    p.add_argument("--sensor", choices=SENSOR_MODES, default="ideal", help="ideal (identity) or realistic chain")
    p.add_argument("--seed", type=random_seed, default=0, help="sensor noise seed")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="controller setting, e.g. observer_speed=0.125, D=-0.4, Q=[10,20,200,110,10]")
    p.add_argument("--log", type=Path, default=None, help="write an MCAP log here")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")


def summarize(result: LoopResult, equilibrium: str, target: np.ndarray | None = None) -> dict[str, object]:
    """Figures of a run against the pose ``target`` (rad; default: the shipped model's ``equilibrium``)."""
    target = np.asarray(EQUILIBRIA[equilibrium] if target is None else target)
    err = np.abs(result.theta - target).max(axis=1)
    outside = np.nonzero(err >= 0.01)[0]
    settled = float(result.t[outside[-1] + 1]) if len(outside) and outside[-1] + 1 < len(result.t) else (
        0.0 if not len(outside) else math.nan)
    return {
        "ticks": len(result.t),
        "duration_s": float(result.t[-1]),
        "final_error_rad": float(err[-1]),
        "max_error_rad": float(err.max()),
        "settled_within_0.01_rad_at_s": settled,
        "peak_abs_u": float(np.max(np.abs(result.u))),
        "saturated_fraction": float(np.mean(np.abs(result.u) >= 1.0)),
    }


def _pose(twin: Twin, equilibrium: str, *, announce: bool = False) -> np.ndarray:
    """The angles of ``equilibrium``: EQUILIBRIA on the rotpend form, else the model's keyframe of that
    name, else qpos0 (said on stderr when ``announce``)."""
    if not announce:
        return np.asarray(EQUILIBRIA[equilibrium], dtype=float)
    model = twin.model
    data = mujoco.MjData(model)
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, equilibrium)
    if key >= 0:
        mujoco.mj_resetDataKeyframe(model, data, key)
    else:
        print(f"rotpend control: model {twin.source} has no keyframe {equilibrium!r}: starting from qpos0",
              file=sys.stderr)
    mujoco.mj_forward(model, data)
    return twin.outputs(data)


def run(args: argparse.Namespace) -> int:
    from twin.logging import LoopLogger

    equilibrium = controller_equilibrium(args.controller)
    spec = load_spec(args.model)
    twin = Twin.from_spec(spec, source=args.model if args.model is not None else DEFAULT_MODEL)
    rotpend_form = twin.joints == JOINTS and twin.motor == ACTUATOR
    if args.controller != "none" and not rotpend_form:
        raise ControllerError(f"controller {args.controller!r} is designed on the rotpend form (joints "
                              f"{', '.join(JOINTS)}, actuator {ACTUATOR}); {twin.source} has joints "
                              f"{', '.join(twin.joints)}: only 'none' runs on it")
    settings = _settings(args.set)
    controller = make_controller(args.controller, spec, **settings)
    disturbances = tuple(parse_disturbance(d) for d in args.disturbance)
    pose = _pose(twin, equilibrium) if rotpend_form else _pose(twin, equilibrium, announce=True)
    if args.initial is not None:
        theta = np.asarray(args.initial, dtype=float)
    else:
        theta = pose + (np.array([0.1, 0.0]) if args.controller == "lqr" else 0.0)
    x0 = np.array([0.0, 0.0, theta[0], theta[1], 0.0])
    if args.log is not None and args.log.suffix.lower() != ".mcap":
        raise OptionError(f"--log {args.log}: expected a .mcap file")
    logger = LoopLogger(args.log) if args.log is not None else None
    try:
        result = run_loop(twin, controller, x0=x0, duration=args.duration, sensor=args.sensor,
                          disturbances=disturbances, logger=logger, seed=args.seed)
    except ControllerError as err:
        partial = getattr(err, "result", None)
        kept = f"; {len(partial.t)} ticks kept in {args.log}" if partial is not None and args.log else ""
        raise ControllerError(f"{err}{kept}") from None
    summary = summarize(result, equilibrium, pose)
    summary.update({"controller": args.controller, "equilibrium": equilibrium, "sensor": args.sensor,
                    "log": str(args.log) if args.log else None})
    if disturbances and args.controller != "none":
        summary["table5"] = disturbance_figures(twin, args.controller, disturbances=disturbances,
                                                duration=args.duration, x0=x0, settings=settings, spec=spec)
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        print()
        return 0
    print(f"{args.controller} at {equilibrium}, {summary['duration_s']:.2f} s, sensor {args.sensor}: "
          f"final error {summary['final_error_rad']:.2e} rad, peak |u| {summary['peak_abs_u']:.3f}, "
          f"saturated {100 * summary['saturated_fraction']:.1f}% of ticks")
    if "table5" in summary:
        for joint, row in summary["table5"].items():  # type: ignore[union-attr]
            print(f"  {joint}: overshoot {row['overshoot_pct']:.2f}%, 2% settling {row['settling_s']:.2f} s "
                  f"= {row['settling_pct']:.1f}% of uncontrolled ({row['uncontrolled_settling_s']:.1f} s)")
    if args.log:
        print(f"  log: {args.log}")
    return 0
