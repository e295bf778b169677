"""Headless simulation of the twin at the lab's sample period with a zero-order-held input."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco import rollout

from twin.errors import ModelError, SimulationError
from twin.model import Twin
from twin.signals import SAMPLE_PERIOD

# MuJoCo's warnings on a diverging simulation; each resets the state unless the model disables autoreset
DIVERGENCE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                       mujoco.mjtWarning.mjWARN_BADQACC)


@dataclass(frozen=True)
class Trajectory:
    """A sampled run: t (N,) s, u (N,) command held on [t_k, t_k+1), x (N, 5) state.

    x columns are (dtheta1, dtheta2, theta1, theta2, T) in rad/s, rad, N m.
    """

    t: np.ndarray
    u: np.ndarray
    x: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.t)
        if self.u.shape != (n,) or self.x.shape != (n, 5):
            raise ValueError(
                f"trajectory shapes disagree: t {self.t.shape}, u {self.u.shape}, x {self.x.shape}"
            )

    @property
    def y(self) -> np.ndarray:
        """Angles (theta1, theta2), shape (N, 2), rad."""
        return self.x[:, 2:4]


def substeps(twin: Twin, h: float = SAMPLE_PERIOD) -> int:
    """Physics steps per sample period; the timestep must divide h."""
    n = h / twin.model.opt.timestep
    if abs(n - round(n)) > 1e-9 or round(n) < 1:
        raise ModelError(f"timestep {twin.model.opt.timestep} s does not divide the sample period {h} s")
    return round(n)


def diverged(data: mujoco.MjData) -> bool:
    """True when MuJoCo has warned of a diverging simulation in ``data`` since its last reset."""
    return any(data.warning[w].number for w in DIVERGENCE_WARNINGS)


def divergence_error(twin: Twin, t: float) -> SimulationError:
    """The one-line error for a simulation of ``twin`` that diverged at time t (s)."""
    return SimulationError(
        f"model {twin.source}: the simulation diverged at t = {t:.4f} s (MuJoCo found a non-finite or huge "
        "position, velocity or acceleration and reset the state); the model is unstable: check its damping, "
        "inertias and timestep")


def _check_rollout(twin: Twin, data: mujoco.MjData, states: np.ndarray, start: float) -> None:
    """Raise SimulationError if the rollout ``states`` (steps, nstate; time first) diverged: MuJoCo warned,
    and the time of the first step that went back in time (a reset) or non-finite is the divergence's."""
    if not diverged(data) and np.all(np.isfinite(states)):
        return
    timestep = float(twin.model.opt.timestep)
    expected = start + timestep * np.arange(1, len(states) + 1)
    bad = (states[:, 0] < expected - 0.5 * timestep) | ~np.all(np.isfinite(states), axis=1)
    step = int(np.argmax(bad)) if np.any(bad) else 0  # none: the first step itself was reset
    raise divergence_error(twin, start + step * timestep)


def simulate(
    twin: Twin,
    x0: np.ndarray,
    u: np.ndarray,
    *,
    h: float = SAMPLE_PERIOD,
    data: mujoco.MjData | None = None,
) -> Trajectory:
    """Open-loop run from state x0 (5,) with command u (N,) held for h each; returns N samples.

    Runs in ``mujoco.rollout`` (native code, GIL released). Commands are clipped to the
    actuator's ctrlrange by MuJoCo itself. A run that diverges (MuJoCo resets it) raises
    SimulationError: it is no result.
    """
    u = np.asarray(u, dtype=float)
    n = substeps(twin, h)
    data = data if data is not None else mujoco.MjData(twin.model)
    twin.set_state(data, np.asarray(x0, dtype=float), u=float(u[0]) if len(u) else 0.0)
    x_start = twin.state(data)
    initial = twin.initial_state_vector(data)
    control = np.zeros((1, (len(u) - 1) * n, twin.model.nu))
    if twin.has_motor:  # the command drives the motor; any other actuator of the rig gets 0
        control[0, :, twin.actuator_id] = np.repeat(u[:-1], n)
    states = [x_start]
    if len(u) > 1:
        state, _ = rollout.rollout(twin.model, data, initial[None], control)
        _check_rollout(twin, data, state[0], float(initial[0]))
        states.extend(twin.states_from_rollout(state[0, n - 1 :: n]))
    t = np.arange(len(u)) * h
    return Trajectory(t=t, u=u, x=np.array(states))
