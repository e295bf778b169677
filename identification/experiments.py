"""Experiments (one logged run each) and their simulation on a candidate model.

An :class:`Experiment` is data only: time, commands per actuator, measured angles per joint, which
joints were held, its kind and train/test split. :func:`predict` simulates it on an MjSpec. It is
generic over names: inputs are actuator names and outputs joint names of the MJCF, so another
rig's model works with its own column map.

Effects that are not rigid-body physics are stored in the MJCF as ``<custom><numeric>`` entries
and applied here, so a model file carries them with it:

- ``effect_deadband_<actuator>``: command dead band d (command units): u -> sign(u) max(|u| - d, 0);
- ``effect_offset_<joint>``: sensor offset (rad) added to the reading;
- ``effect_deadzone_<joint>``: "lo hi" (rad, of the wrapped angle in [0, 2 pi)): the reading is
  clamped to lo while the wrapped angle lies in [lo, hi], as the seed's sensors do (2.2).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
from mujoco import rollout

from twin.effects import command_effects, reading_effects
from twin.errors import DatasetError, ModelError
from twin.model import BACKLASH_SUFFIX, compile_spec, fix_joints

# An experiment's simulation reads states, never sensordata, and the rig is one kinematic tree (one
# constraint island at most): sensor evaluation and island discovery are skipped. The trajectories
# are bitwise the same (tests/test_effects.py, every library effect); a step with backlash
# and dry friction costs ~10% less.
_UNUSED_STAGES = int(mujoco.mjtDisableBit.mjDSBL_SENSOR | mujoco.mjtDisableBit.mjDSBL_ISLAND)

KINDS = ("free_swing", "step", "chirp", "sine", "sine_ramp", "waveform", "closed_loop", "other")
SPLITS = ("train", "test")


@dataclass(frozen=True)
class Experiment:
    """One run: t (N,) s on a regular grid, u (N, nu) commands, y (N, ny) measured angles (rad).

    ``inputs`` names the actuators (columns of u), ``outputs`` the joints (columns of y). ``fixed``
    maps held joints to their angle. ``controller`` holds the settings of the controller that ran a
    closed-loop record (None for open-loop runs).
    """

    name: str
    kind: str
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    split: str = "train"
    inputs: tuple[str, ...] = ("motor",)
    outputs: tuple[str, ...] = ("theta1", "theta2")
    fixed: Mapping[str, float] = field(default_factory=dict)
    source: str = ""
    controller: Mapping[str, object] | None = None

    def __post_init__(self) -> None:
        where = self.source or self.name
        if self.kind not in KINDS:
            raise DatasetError(f"{where}: kind {self.kind!r} is not one of {', '.join(KINDS)}")
        if self.split not in SPLITS:
            raise DatasetError(f"{where}: split {self.split!r} is not one of {', '.join(SPLITS)}")
        n = len(self.t)
        if n < 2:
            raise DatasetError(f"{where}: needs at least two samples")
        if self.u.shape != (n, len(self.inputs)):
            raise DatasetError(f"{where}: u has shape {self.u.shape}, expected {(n, len(self.inputs))}")
        if self.y.shape != (n, len(self.outputs)):
            raise DatasetError(f"{where}: y has shape {self.y.shape}, expected {(n, len(self.outputs))}")
        dt = np.diff(self.t)
        if not np.allclose(dt, dt[0], rtol=1e-6, atol=1e-9) or dt[0] <= 0:
            raise DatasetError(f"{where}: time is not a regular increasing grid")

    @property
    def h(self) -> float:
        """Sample period in s."""
        return float(self.t[1] - self.t[0])

    @property
    def free_outputs(self) -> tuple[str, ...]:
        """Outputs whose joint moves during the run (not held)."""
        return tuple(name for name in self.outputs if name not in self.fixed)


def _numeric(model: mujoco.MjModel, name: str) -> np.ndarray | None:
    nid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if nid < 0:
        return None
    adr, size = int(model.numeric_adr[nid]), int(model.numeric_size[nid])
    return np.array(model.numeric_data[adr : adr + size])


def apply_input_effects(model: mujoco.MjModel, actuator: str, u: np.ndarray) -> np.ndarray:
    """Command as the motor sees it (the dead band); see :func:`twin.effects.command_effects`."""
    return command_effects(model, actuator, u)


def apply_measurement_effects(model: mujoco.MjModel, joint: str, theta: np.ndarray) -> np.ndarray:
    """Reading of a joint's sensor (dead zone, offset); see :func:`twin.effects.reading_effects`."""
    return reading_effects(model, joint, theta)


@dataclass(frozen=True)
class Addresses:
    """Where an experiment's free output joints and its inputs live in a compiled model."""

    qpos: tuple[tuple[int, ...], ...]  # per output joint: its qpos address and its backlash's
    dof: tuple[int, ...]
    act: tuple[int, ...]  # per input: actuator id


def addresses(model: mujoco.MjModel, exp: Experiment) -> Addresses:
    """Resolve, by name, the qpos/dof addresses of ``exp``'s free outputs and its actuator ids."""
    qpos, dof = [], []
    for name in exp.free_outputs:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise ModelError(f"{exp.source or exp.name}: model has no joint {name!r}")
        adrs = [int(model.jnt_qposadr[jid])]
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name + BACKLASH_SUFFIX)
        if bid >= 0:
            adrs.append(int(model.jnt_qposadr[bid]))
        qpos.append(tuple(adrs))
        dof.append(int(model.jnt_dofadr[jid]))
    acts = []
    for name in exp.inputs:
        aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
        acts.append(aid)  # -1: actuator removed with a held joint; its command is ignored
    return Addresses(tuple(qpos), tuple(dof), tuple(acts))


def compile_for(spec: mujoco.MjSpec, exp: Experiment) -> mujoco.MjModel:
    """Compile ``spec`` with the experiment's held joints removed (exact, see fix_joints), for
    simulating it: sensors and island discovery are switched off (:data:`_UNUSED_STAGES`)."""
    if exp.fixed:
        spec = fix_joints(spec, exp.fixed)
    model = compile_spec(spec, source=exp.source or exp.name)
    model.opt.disableflags |= _UNUSED_STAGES
    return model


def predict(
    model: mujoco.MjModel,
    experiments: Sequence[Experiment],
    *,
    initial: Sequence[Mapping[str, tuple[float, float]] | None] | None = None,
    nthread: int | None = None,
) -> list[np.ndarray]:
    """Simulate experiments (all compiled into the same ``model``) and return predicted y per run.

    Each run starts at rest from its first measured angles (less the model's sensor offset, if
    any) unless ``initial[i]`` maps a joint to
    (angle rad, velocity rad/s). Commands are zero-order held for one sample period and pass
    through the input effects; readings pass through the measurement effects. Returns arrays of
    shape (N_i, len(outputs)); held outputs read their held angle. Runs of different length are
    batched in one ``mujoco.rollout`` call, padded with their last command.
    """
    if not experiments:
        return []
    initial = list(initial) if initial is not None else [None] * len(experiments)
    data = mujoco.MjData(model)
    spec_state = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nsub_f = experiments[0].h / model.opt.timestep
    nsub = round(nsub_f)
    if abs(nsub_f - nsub) > 1e-6 or nsub < 1:
        raise ModelError(
            f"timestep {model.opt.timestep} s does not divide the sample period {experiments[0].h} s"
        )
    nmax = max(len(e.t) for e in experiments)
    states0, controls, addrs = [], [], []
    for exp, init in zip(experiments, initial, strict=True):
        adr = addresses(model, exp)
        addrs.append(adr)
        mujoco.mj_resetData(model, data)
        for k, name in enumerate(exp.free_outputs):
            col = exp.outputs.index(name)
            offset = _numeric(model, f"effect_offset_{name}")
            reading = float(exp.y[0, col]) - (float(offset[0]) if offset is not None else 0.0)
            angle, velocity = (init or {}).get(name, (reading, 0.0))
            data.qpos[adr.qpos[k][0]] = angle
            data.qvel[adr.dof[k]] = velocity
        state = np.empty(mujoco.mj_stateSize(model, spec_state))
        mujoco.mj_getState(model, data, state, spec_state)
        states0.append(state)
        ctrl = np.zeros((nmax - 1, model.nu))
        for j, (name, aid) in enumerate(zip(exp.inputs, adr.act, strict=True)):
            if aid < 0:
                continue
            u = apply_input_effects(model, name, exp.u[:, j])
            padded = np.concatenate([u[:-1], np.full(nmax - len(u), u[-1])]) if nmax > len(u) else u[:-1]
            ctrl[:, aid] = padded
        controls.append(np.repeat(ctrl, nsub, axis=0))
    if nmax > 1:
        datas = [mujoco.MjData(model) for _ in range(max(1, nthread or 1))]
        states, _ = rollout.rollout(model, datas, np.array(states0), np.array(controls))
    out = []
    for i, (exp, adr) in enumerate(zip(experiments, addrs, strict=True)):
        n = len(exp.t)
        traj = (
            np.vstack([states0[i][None], states[i, nsub - 1 :: nsub][: n - 1]]) if n > 1 else states0[i][None]
        )
        y = np.empty((n, len(exp.outputs)))
        free = exp.free_outputs
        for col, name in enumerate(exp.outputs):
            if name in exp.fixed:
                y[:, col] = exp.fixed[name]
                continue
            angle = traj[:, 1 + np.array(adr.qpos[free.index(name)])].sum(axis=1)
            y[:, col] = apply_measurement_effects(model, name, angle)
        out.append(y)
    return out


def residuals(experiments: Sequence[Experiment], predictions: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Measured minus predicted angles per run, shape (N_i, ny) each."""
    return [e.y - p for e, p in zip(experiments, predictions, strict=True)]
