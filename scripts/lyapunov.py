"""Largest Lyapunov exponent of the shipped twin on the virtual lab's driven runs, and on a swing-up.

Each driven run (both joints free: a double pendulum) of the default virtual lab
(identification.lab.make_lab_dataset, seed 0, no hidden effect) is simulated on the shipped
model from rest at its first reading and from a start whose free angles are moved by 1e-6 rad,
with the run's commands. The separation of the two trajectories, in angles and in velocities over
the fastest pendulum frequency of the rig (sqrt(gravity torque / inertia) per hinge, so a free
swing's separation does not oscillate between angle and velocity), grows like exp(lambda t) once
the perturbation has turned into its fastest direction: lambda is the slope of log(separation)
fitted by least squares after the first 0.25 s and while the separation is below 1e-3 rad (far
below the 1 rad on which the dynamics bend, so the growth is still the linearized flow's). A run
whose separation does not grow has lambda <= 0. For contrast, swing-up drives: the same twin from
down-down under sines of 0.4 ... 0.8 command at 1.2 ... 1.5 Hz (near link 2's resonance), of which
those that take a joint more than pi from its start (over the top: the regime in which a double
pendulum is chaotic) are listed. The last column is what a 1 mrad start error becomes over one
window of identification.diagnosis.windows.WINDOW_SECONDS: exp(lambda T) mrad.

    python scripts/lyapunov.py
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import mujoco
import numpy as np

from identification.compare import replays
from identification.dataset import load_dataset
from identification.diagnosis.windows import SMALL, TRANSIENT, WINDOW_SECONDS, exponent, separation
from identification.experiments import Experiment
from identification.lab import DOWN_DOWN, make_lab_dataset
from twin import signals
from twin.model import load_spec
from twin.sensors import sensor_chain_from_model

SWING_UP_AMPLITUDES = (0.4, 0.5, 0.6, 0.8)  # sine command (normalized)
SWING_UP_FREQUENCIES = (1.2, 1.3, 1.4, 1.5)  # Hz
SWING_UP_SECONDS = 8.0
_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS


def sensor_noise(model: mujoco.MjModel, joint: str) -> float:
    """Standard deviation (rad) of a reading of ``joint`` by the MJCF's sensor chain: its voltage
    noise and its ADC's lsb^2 / 12, over the gain gamma1 (V/rad)."""
    chain = sensor_chain_from_model(model, joint)
    lsb = chain.lsb if chain.lsb is not None else 0.0
    return math.hypot(chain.noise, lsb / math.sqrt(12)) / abs(chain.gamma1)


def swing_ups() -> list[Experiment]:
    """Sine drives from down-down near link 2's resonance (SWING_UP_AMPLITUDES x _FREQUENCIES)."""
    t = signals.time_grid(SWING_UP_SECONDS)
    return [Experiment(f"sine {a:g} @{f:g}Hz", "sine", t, signals.sine(t, amplitude=a, frequency=f)[:, None],
                       np.tile(DOWN_DOWN, (len(t), 1)))
            for a in SWING_UP_AMPLITUDES for f in SWING_UP_FREQUENCIES]  # fmt: skip


def _line(exp: Experiment, kind: str, lam: float, span: float) -> str:
    grown = math.exp(max(lam, 0.0) * WINDOW_SECONDS)
    return f"{exp.name:<16} {kind:<10} {lam:>+10.2f} {span:>9.2f} {grown:>8.2f} mrad"


def main() -> None:
    spec = load_spec()
    with tempfile.TemporaryDirectory(prefix="lyapunov_") as tmp:
        runs = list(load_dataset(make_lab_dataset(Path(tmp) / "lab", effects={}, seed=0)).experiments)
    driven = [e for e in runs if len(e.free_outputs) >= 2 and replays(e)]
    model = spec.compile()
    print("sensor noise (the MJCF's sensor chain): "
          + ", ".join(f"{j} {1e3 * sensor_noise(model, j):.2f} mrad" for j in driven[0].free_outputs))  # fmt: skip
    print(f"window {WINDOW_SECONDS} s; lambda fitted after {TRANSIENT} s while the separation < {SMALL} rad")
    print(f"{'run':<16} {'kind':<10} {'lambda 1/s':>10} {'fitted s':>9} {'1 mrad ->':>10}")
    by_kind: dict[str, list[float]] = {}
    for exp in driven:
        t, sep, _ = separation(spec, exp)
        lam, span = exponent(t, sep)
        by_kind.setdefault(exp.kind, []).append(lam)
        print(_line(exp, exp.kind, lam, span))
    drives = swing_ups()
    for exp in drives:
        t, sep, excursion = separation(spec, exp)
        if excursion > math.pi:
            lam, span = exponent(t, sep)
            by_kind.setdefault("swing-up", []).append(lam)
            print(_line(exp, "swing-up", lam, span))
    print(f"swing-up drives over the top: {len(by_kind.get('swing-up', []))} of {len(drives)}")
    print("lambda per kind (1/s, smallest ... median ... largest): " + "; ".join(
        f"{k} {min(v):+.2f} ... {float(np.median(v)):+.2f} ... {max(v):+.2f}" for k, v in by_kind.items()))  # fmt: skip


if __name__ == "__main__":
    main()
