"""``rotpend replay run.mcap``: re-simulate a logged run open loop (logged commands) or closed loop.

Open loop starts from the logged full physics state and applies the logged motor input and
disturbance torque tick by tick; closed loop rebuilds the logged controller (name + settings from
the log's metadata) and runs it with the logged sensor mode, seed and disturbances. The model is
the MJCF stored in the log unless ``--model`` is given. Open-loop replay around an unstable
equilibrium diverges as soon as the model differs from the plant: it is detected and reported.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from twin.controllers import make_controller
from twin.errors import LogError, ModelError, OptionError
from twin.files import atomic_output
from twin.logging import LogData, read_log
from twin.loop import TorqueImpulse, parse_disturbance, run_loop
from twin.model import JOINTS, Twin, load_spec, spec_from_string
from twin.simulate import substeps

DIVERGED_RAD = 0.5


def nrmse(y: np.ndarray, y_hat: np.ndarray) -> float:
    """||y - y_hat|| / ||y - mean(y)|| (0 is perfect; NOTES erratum 5)."""
    den = float(np.linalg.norm(y - np.mean(y)))
    num = float(np.linalg.norm(y - y_hat))
    return num / den if den > 0 else (0.0 if num == 0 else float("inf"))


@dataclass(frozen=True)
class ReplayResult:
    """Logged and replayed t (N,), angles (N, n) of ``joints``, command u (N,); per-signal NRMSE and max error."""

    mode: str
    t: np.ndarray
    logged: np.ndarray
    replayed: np.ndarray
    u_logged: np.ndarray
    u_replayed: np.ndarray
    diverged_at: float | None
    joints: tuple[str, ...] = JOINTS

    def figures(self) -> dict[str, dict[str, float]]:
        out = {}
        for i, name in enumerate(self.joints):
            ok = np.isfinite(self.replayed[:, i])
            out[name] = {"nrmse": nrmse(self.logged[ok, i], self.replayed[ok, i]),
                         "max_error": float(np.max(np.abs(self.logged[ok, i] - self.replayed[ok, i])))}
        out["u"] = {"nrmse": nrmse(self.u_logged, self.u_replayed),
                    "max_error": float(np.max(np.abs(self.u_logged - self.u_replayed)))}
        return out


def _twin_for(log: LogData, model: Path | None) -> tuple[Twin, mujoco.MjSpec]:
    if model is not None:
        spec = load_spec(model)
        return Twin.from_spec(spec, source=model), spec
    xml = log.model_xml
    if not xml:
        raise LogError(f"{log.path}: no model.xml attachment; pass --model")
    source = f"{log.path}:model.xml"
    try:
        spec = spec_from_string(xml, source=source)
    except ModelError as err:
        raise LogError(str(err)) from None
    return Twin.from_spec(spec, source=source), spec


def replay_open(log: LogData, twin: Twin) -> ReplayResult:
    """Apply the logged u_applied and disturbance torque from the logged initial state."""
    x_log = log.state()
    t = log.field("control", "t")[: len(x_log)]
    u_applied = log.field("control", "u_applied")[: len(t)]
    tau = log.field("control", "tau_disturbance")[: len(t)]
    run = log.run
    n = len(twin.joints)
    joint = twin.rig.joint_names[-1]
    for text in run.get("disturbances", []):  # type: ignore[union-attr]
        d = parse_disturbance(str(text))
        if isinstance(d, TorqueImpulse):
            joint = d.on(twin).joint
    h = float(run.get("h", 0.005))  # type: ignore[arg-type]
    n_sub = substeps(twin, h)
    data = mujoco.MjData(twin.model)
    initial = log.initial_state
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    if initial is not None and initial.size == mujoco.mj_stateSize(twin.model, spec):
        mujoco.mj_setState(twin.model, data, initial, spec)
        mujoco.mj_forward(twin.model, data)
    else:
        twin.set_state(data, x_log[0])
    aid, dof = twin.actuator_id, twin.dof_adr(joint)
    out = np.full((len(t), n), np.nan)
    diverged = None
    for k in range(len(t)):
        out[k] = twin.outputs(data)
        if diverged is None and not np.all(np.abs(out[k] - x_log[k, n : 2 * n]) < DIVERGED_RAD):
            diverged = float(t[k])
        data.ctrl[aid] = u_applied[k]
        data.qfrc_applied[:] = 0.0
        data.qfrc_applied[dof] = tau[k]
        for _ in range(n_sub):
            mujoco.mj_step(twin.model, data)
    return ReplayResult("open", t, x_log[:, n : 2 * n], out, u_applied, u_applied.copy(), diverged, twin.joints)


def replay_closed(log: LogData, twin: Twin, spec: mujoco.MjSpec) -> ReplayResult:
    """Rebuild the logged controller and run it in the loop with the logged settings."""
    name, settings = log.controller
    if name in ("", "open_loop"):
        raise LogError(f"{log.path}: the log has no controller to replay closed loop; use --mode open")
    run = log.run
    x_log = log.state()
    t = log.field("control", "t")[: len(x_log)]
    controller = make_controller(name, spec, **settings)
    sensor = run.get("sensor", {})
    result = run_loop(
        twin, controller, x0=np.asarray(run["x0"], dtype=float), duration=float(t[-1]),
        sensor=str(sensor.get("mode", "ideal")) if isinstance(sensor, dict) else "ideal",
        disturbances=tuple(parse_disturbance(str(d)) for d in run.get("disturbances", [])),  # type: ignore[union-attr]
        seed=int(run.get("seed", 0)),  # type: ignore[arg-type]
        h=float(run.get("h", 0.005)),  # type: ignore[arg-type]
        sensor_initial=np.asarray(run["sensor_initial"]) if "sensor_initial" in run else None,
    )
    n = min(len(t), len(result.t))
    return ReplayResult("closed", t[:n], x_log[:n, 2:4], result.theta[:n],
                        log.field("control", "u")[:n], result.u[:n], None, twin.joints)


def replay_log(path: str | Path, *, model: Path | None = None, mode: str = "open") -> ReplayResult:
    if mode not in ("open", "closed"):
        raise OptionError(f"--mode {mode!r}: expected open or closed")
    log = read_log(path)
    twin, spec = _twin_for(log, model)
    return replay_open(log, twin) if mode == "open" else replay_closed(log, twin, spec)


def plot(result: ReplayResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, name in enumerate(result.joints[:2]):
        axes[i].plot(result.t, result.logged[:, i], label="logged")
        axes[i].plot(result.t, result.replayed[:, i], "--", label=f"replayed ({result.mode} loop)")
        axes[i].set_ylabel(f"{name} [rad]")
    axes[2].plot(result.t, result.u_logged, label="logged")
    axes[2].plot(result.t, result.u_replayed, "--", label="replayed")
    axes[2].set_ylabel("u [-]")
    axes[2].set_xlabel("t [s]")
    axes[0].legend()
    if result.diverged_at is not None:
        for ax in axes:
            ax.axvline(result.diverged_at, color="r", lw=0.8)
    fig.tight_layout()
    try:
        with atomic_output(path) as tmp:
            fig.savefig(tmp, format=path.suffix.lstrip(".") or "png")
    finally:
        plt.close(fig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", type=Path, help="MCAP log written by rotpend control / simulate")
    p.add_argument("--model", type=Path, default=None, help="MJCF to replay on (default: the one stored in the log)")
    p.add_argument("--mode", choices=("open", "closed"), default="open", help="logged commands or logged controller")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.add_argument("--plot", type=Path, default=None, help="write logged vs replayed as a PNG")


def run(args: argparse.Namespace) -> int:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = replay_log(args.log, model=args.model, mode=args.mode)
    for w in caught:
        print(f"rotpend replay: warning: {w.message}", file=sys.stderr)
    figures = result.figures()
    summary = {"log": str(args.log), "mode": result.mode, "ticks": len(result.t), "figures": figures,
               "diverged_at_s": result.diverged_at}
    if args.plot is not None:
        plot(result, args.plot)
        summary["plot"] = str(args.plot)
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        print()
    else:
        print(f"replay ({result.mode} loop) of {args.log}, {len(result.t)} ticks:")
        for name, row in figures.items():
            print(f"  {name}: NRMSE {row['nrmse']:.3g}, max error {row['max_error']:.3g}")
    if result.diverged_at is not None:
        print(f"rotpend replay: open-loop replay diverged at t = {result.diverged_at:.3f} s "
              f"(|error| > {DIVERGED_RAD} rad): the run is around an unstable equilibrium and the model differs "
              "from the logged plant; use --mode closed", file=sys.stderr)
    return 0
