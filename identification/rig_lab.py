"""A virtual lab for any torque-driven hinge rig: a logger-like dataset from a hidden "true" plant.

:mod:`identification.lab` is the shipped rotpend's lab. This one takes ANY MJCF whose actuators
are all torque sources on hinges (``<motor>``: torque = ctrl, no dynamics, no bias), such as
tests/data/torque_pendulum.xml (hinges ``shoulder``/``elbow``, angle 0 hanging down), and writes
what a lab with that rig and a plain logger would record. ``rotpend lab --model M`` comes here
when M is such a rig (:func:`is_torque_rig`).

The true plant (hidden; :func:`true_plant`, :func:`hidden_effects`):

- the MJCF with each body's mass, centre-of-mass offset and inertia and each hinge's viscous
  damping scaled by a factor drawn from U(1 - 5%, 1 + 5%) (numpy ``default_rng(seed)``); the
  kinematics (link lengths, axes) are the drawing's and stay;
- dry friction (MuJoCo ``frictionloss``) on every hinge, sized relative to the hinge's largest
  gravity torque m g c (:func:`gravity_torques`): 2% on the first (base) hinge, 5% on the others;
- rotor inertia (``armature``) on the last hinge: 40% of the inertia that hinge sees at qpos0;
- on the first hinge, an atan-smoothed friction ``tau = -F (2/pi) atan(qdot / v0)`` with F = 1%
  of its gravity torque and v0 = 0.3 rad/s: viscous (F 2/(pi v0)) at low speed, Coulomb (F) at
  high speed, which no library effect is. MJCF has no element for it: the lab's own
  ``mj_step`` loop applies it through ``qfrc_applied`` (evaluated at the start of each step,
  held over the step; the step is at most the MJCF's timestep). At speeds well above v0 the
  first hinge's dry friction is frictionloss + F (the ``coulomb_equivalent`` in the truth).

Experiments (9 runs of 6-10 s, :func:`plan`): three free swings with zero torque (first hinge
displaced 0.6 rad; last hinge 1.2 rad; both, -0.9 and +0.9 rad), chirps on the first actuator, on
the last, and on all, two multisines on all actuators and one PRBS (40 ms bit clock) on all.
Torque amplitudes are fractions of each driven hinge's gravity torque (within 80% of the
actuator's ctrlrange). Forced runs start at rest hanging (qpos0); swings at rest at their start.
Splits: ``swing_03``, ``chirp_03`` and ``multisine_02`` are test runs, the rest train.

Timing and sensing (:data:`NOMINAL_PERIOD` and below): the logger samples nominally every 5 ms
with jitter: each step is drawn in whole microseconds, 85% from N(5 ms, 0.2 ms) and 15% uniformly
from [1.2, 8.4] ms, always within [1.2, 8.4] ms (``regular=True`` writes steps of exactly 5 ms).
The torque applied at sample k is held over [t_k, t_k+1): the physics takes ceil((t_k+1 - t_k) /
timestep) equal RK4 steps over exactly that interval. Recorded torques are the MEASURED ones: the
applied torque plus N(0, 2 mN m) noise, quantized to 0.1 mN m. Angles: the true angle plus
N(0, 1 mrad) noise, quantized to a 4096-count encoder (1.53 mrad).

Files: ``DIR/dataset.toml`` (a column map from the logger's names to the MJCF's) and one CSV
per run with columns ``time,tau_<joint>...,q_<joint>...`` (for the torque pendulum:
``time,tau_shoulder,tau_elbow,q_shoulder,q_elbow``). The truth is written BESIDE the folder,
never inside it: ``DIR_truth.toml`` (seed, factors, every perturbed and nominal value, the hidden
effects, the noise and timing, each run's true start) and ``DIR_truth.xml`` (the true plant with
its frictionloss and armature; the atan law is in the TOML only). Deterministic per seed.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import mujoco
import numpy as np

from identification.dataset import MANIFEST, toml_text
from twin.errors import ModelError, OptionError
from twin.files import atomic_write
from twin.model import compile_spec, load_spec
from twin.parameters import to_xml

NOMINAL_PERIOD = 0.005  # s
STEP_RANGE_US = (1200, 8400)  # logger steps, microseconds
_JITTER_US = 200.0  # standard deviation of an ordinary step around the nominal period
_OUTLIER_SHARE = 0.15  # share of steps drawn uniformly over STEP_RANGE_US
ANGLE_NOISE = 1e-3  # rad, standard deviation
ENCODER_COUNTS = 4096  # per turn
TORQUE_NOISE = 2e-3  # N m, standard deviation of the torque measurement
TORQUE_RESOLUTION = 1e-4  # N m
PERTURBATION = 0.05
FRICTION_SHARE = (0.02, 0.05)  # frictionloss / (m g c): first hinge, the others
ARMATURE_SHARE = 0.4  # armature / inertia the last hinge sees at qpos0
ATAN_SHARE = 0.01  # F / (m g c) of the atan law on the first hinge
ATAN_V0 = 0.3  # rad/s
PRBS_BIT = 0.04  # s
CHIRP_SHARE, MULTISINE_SHARE, PRBS_SHARE = 0.15, 0.1, 0.1  # torque amplitude / (m g c)
_FORCED_INPUT_LIMIT = 0.8  # share of the ctrlrange an applied torque may use
TEST_RUNS = ("swing_03", "chirp_03", "multisine_02")


# -- the rig -------------------------------------------------------------------------------------
def is_torque_rig(spec: mujoco.MjSpec) -> bool:
    """Whether every joint is a hinge and every actuator a plain torque source on one (``<motor>``)."""
    if not spec.actuators or not spec.joints:
        return False
    if any(j.type != mujoco.mjtJoint.mjJNT_HINGE for j in spec.joints):
        return False
    return all(
        a.trntype == mujoco.mjtTrn.mjTRN_JOINT
        and a.dyntype == mujoco.mjtDyn.mjDYN_NONE
        and a.gaintype == mujoco.mjtGain.mjGAIN_FIXED
        and a.biastype == mujoco.mjtBias.mjBIAS_NONE
        for a in spec.actuators
    )


@dataclass(frozen=True)
class Rig:
    """Names of a torque rig: hinges in tree order, actuators with their hinge and ctrlrange."""

    joints: tuple[str, ...]
    actuators: tuple[str, ...]
    driven: tuple[str, ...]  # hinge of each actuator
    ctrlrange: tuple[tuple[float, float], ...]

    @classmethod
    def from_spec(cls, spec: mujoco.MjSpec, *, source: object = "<model>") -> Rig:
        if not is_torque_rig(spec):
            raise ModelError(f"{source}: the rig lab needs hinges driven by torque sources (<motor>) only")
        model = compile_spec(spec, source=source)
        ranges = []
        for a in range(model.nu):
            lo, hi = (float(v) for v in model.actuator_ctrlrange[a])
            ranges.append((lo, hi) if model.actuator_ctrllimited[a] and lo < hi else (-math.inf, math.inf))
        name = lambda kind, i: mujoco.mj_id2name(model, kind, i)  # noqa: E731
        return cls(
            joints=tuple(name(mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)),
            actuators=tuple(name(mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in range(model.nu)),
            driven=tuple(name(mujoco.mjtObj.mjOBJ_JOINT, int(model.actuator_trnid[a, 0])) for a in range(model.nu)),
            ctrlrange=tuple(ranges),
        )


def gravity_torques(model: mujoco.MjModel) -> np.ndarray:
    """Largest gravity torque about each hinge (N m): m g c of the subtree it carries, at qpos0.

    m is the subtree's mass, c the distance of its centre of mass from the hinge axis, g the part
    of gravity perpendicular to the axis: the torque with the subtree turned horizontal.
    """
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    g = np.asarray(model.opt.gravity, dtype=float)
    out = np.empty(model.njnt)
    for j in range(model.njnt):
        body = int(model.jnt_bodyid[j])
        axis = data.xaxis[j]
        r = data.subtree_com[body] - data.xanchor[j]
        r_perp, g_perp = r - (r @ axis) * axis, g - (g @ axis) * axis
        out[j] = model.body_subtreemass[body] * np.linalg.norm(g_perp) * np.linalg.norm(r_perp)
    return out


def joint_inertias(model: mujoco.MjModel) -> np.ndarray:
    """Inertia each hinge sees at qpos0 (kg m^2): the diagonal of the joint-space mass matrix."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    return np.array([full[model.jnt_dofadr[j], model.jnt_dofadr[j]] for j in range(model.njnt)])


# -- the true plant ------------------------------------------------------------------------------
def _parameters(spec: mujoco.MjSpec) -> dict[str, object]:
    """The perturbed parameters by name: body mass, com (ipos), inertia; hinge damping."""
    out: dict[str, object] = {}
    for body in spec.bodies[1:]:
        out[f"{body.name}.mass"] = float(body.mass)
        out[f"{body.name}.com"] = [float(v) for v in body.ipos]
        out[f"{body.name}.inertia"] = [float(v) for v in body.inertia]
    for joint in spec.joints:
        out[f"{joint.name}.damping"] = float(joint.damping[0])
    return out


def true_plant(spec: mujoco.MjSpec, *, seed: int) -> tuple[mujoco.MjSpec, dict[str, float]]:
    """Copy of ``spec`` with its inertial parameters and damping scaled by U(1 - 5%, 1 + 5%).

    Returns the copy and the factor of each parameter (names as :func:`_parameters`).
    """
    out = spec.copy()
    bodies, joints = list(out.bodies[1:]), list(out.joints)
    rng = np.random.default_rng(seed)
    f = 1.0 + rng.uniform(-PERTURBATION, PERTURBATION, size=3 * len(bodies) + len(joints))
    factors: dict[str, float] = {}
    for i, body in enumerate(bodies):
        fm, fc, fi = f[3 * i : 3 * i + 3]
        body.mass = body.mass * fm
        body.ipos = np.asarray(body.ipos) * fc
        body.inertia = np.asarray(body.inertia) * fi
        if not math.isnan(body.fullinertia[0]):
            body.fullinertia = np.asarray(body.fullinertia) * fi
        factors.update({f"{body.name}.mass": fm, f"{body.name}.com": fc, f"{body.name}.inertia": fi})
    for k, joint in enumerate(joints):
        fd = f[3 * len(bodies) + k]
        joint.damping = [joint.damping[0] * fd, *joint.damping[1:]]
        factors[f"{joint.name}.damping"] = fd
    return out, {k: float(v) for k, v in factors.items()}


@dataclass(frozen=True)
class Hidden:
    """The hidden effects: frictionloss and armature per hinge, the atan law (hinge, F, v0)."""

    frictionloss: Mapping[str, float]
    armature: Mapping[str, float]
    atan: tuple[str, float, float] | None = None

    def coulomb_equivalent(self) -> dict[str, float]:
        """Dry friction of each hinge at speeds well above v0: frictionloss plus the atan law's F."""
        out = dict(self.frictionloss)
        if self.atan is not None:
            joint, force, _ = self.atan
            out[joint] = out.get(joint, 0.0) + force
        return out


def hidden_effects(spec: mujoco.MjSpec, rig: Rig) -> Hidden:
    """The lab's effects at the scale of the rig ``spec`` (see the module docstring)."""
    model = compile_spec(spec, source="true plant")
    mgc, inertia = gravity_torques(model), joint_inertias(model)
    first, last = rig.joints[0], rig.joints[-1]
    friction = {j: float(FRICTION_SHARE[0 if i == 0 else 1] * mgc[i]) for i, j in enumerate(rig.joints)}
    return Hidden(
        frictionloss=friction,
        armature={last: float(ARMATURE_SHARE * inertia[-1])},
        atan=(first, float(ATAN_SHARE * mgc[0]), ATAN_V0),
    )


def with_effects(spec: mujoco.MjSpec, hidden: Hidden) -> mujoco.MjSpec:
    """Copy of ``spec`` with ``hidden``'s frictionloss and armature (the atan law is not MJCF)."""
    out = spec.copy()
    for name, value in hidden.frictionloss.items():
        out.joint(name).frictionloss = value
    for name, value in hidden.armature.items():
        out.joint(name).armature = value
    return out


# -- experiments ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Run:
    """One planned run: its name, kind, duration, true start (qpos) and applied torques u(t)."""

    name: str
    kind: str
    duration: float
    start: tuple[float, ...]
    torque: Callable[[np.ndarray], np.ndarray]  # t (N,) -> (N, nu) N m
    about: str
    split: str = "train"


def _chirp(t: np.ndarray, amplitude: float, f0: float, f1: float, duration: float) -> np.ndarray:
    fade = np.clip(np.minimum(t, duration - t) / 0.5, 0.0, 1.0)  # 0.5 s ramps in and out
    return amplitude * fade * np.sin(2 * math.pi * (f0 * t + (f1 - f0) * t**2 / (2 * duration)))


def _multisine(t: np.ndarray, amplitude: float, freqs: np.ndarray, phases: np.ndarray) -> np.ndarray:
    fade = np.clip(t / 0.5, 0.0, 1.0)
    wave = np.sin(2 * math.pi * freqs[None, :] * t[:, None] + phases[None, :]).sum(axis=1)
    return amplitude * fade * wave / math.sqrt(len(freqs) / 2)


def _prbs_bits(n: int) -> np.ndarray:
    """A maximum-length 9-bit LFSR sequence (period 511) as +-1, from the all-ones state."""
    from identification.lab import prbs

    return prbs(np.arange(n))


def _amplitudes(rig: Rig, mgc: np.ndarray, share: float) -> np.ndarray:
    """Torque amplitude per actuator: ``share`` of its hinge's gravity torque, within its range."""
    out = []
    for hinge, (lo, hi) in zip(rig.driven, rig.ctrlrange, strict=True):
        limit = _FORCED_INPUT_LIMIT * min(-lo, hi)
        out.append(min(share * float(mgc[rig.joints.index(hinge)]), limit))
    return np.array(out)


def _unused(t: np.ndarray, a: int) -> np.ndarray:
    raise AssertionError("a free swing has no torque to evaluate")


def _only(columns: Sequence[int], nu: int, fn: Callable[[np.ndarray, int], np.ndarray]) -> Callable:
    def torque(t: np.ndarray) -> np.ndarray:
        u = np.zeros((len(t), nu))
        for a in columns:
            u[:, a] = fn(t, a)
        return u

    return torque


def plan(rig: Rig, mgc: np.ndarray, *, seed: int) -> list[Run]:
    """The nine runs for ``rig`` (see the module docstring); multisine phases from ``seed``."""
    n, nu = len(rig.joints), len(rig.actuators)
    rng = np.random.default_rng([seed, 3])
    zero = tuple(0.0 for _ in range(n))
    starts = [(0, 0.6), (n - 1, 1.2)]
    runs = []
    for k, (j, angle) in enumerate(starts, start=1):
        q0 = tuple(angle if i == j else 0.0 for i in range(n))
        runs.append(Run(f"swing_{k:02d}", "free_swing", 8.0, q0, _only((), nu, _unused), f"free swing from {q0}"))
    q0 = tuple(-0.9 if i % 2 == 0 else 0.9 for i in range(n))
    runs.append(Run("swing_03", "free_swing", 8.0, q0, _only((), nu, _unused), f"free swing from {q0}"))
    chirp_amp = _amplitudes(rig, mgc, CHIRP_SHARE)
    bands = {0: (0.2, 3.0), nu - 1: (0.3, 4.0)}
    for k, (cols, duration) in enumerate((((0,), 10.0), ((nu - 1,), 10.0), (tuple(range(nu)), 8.0)), start=1):
        def fn(t, a, _d=duration):
            f0, f1 = bands.get(a, (0.2, 3.0))
            return _chirp(t, chirp_amp[a], f0, f1, _d)
        names = ", ".join(rig.actuators[a] for a in cols)
        runs.append(Run(f"chirp_{k:02d}", "chirp", duration, zero, _only(cols, nu, fn), f"chirp on {names}"))
    ms_amp = _amplitudes(rig, mgc, MULTISINE_SHARE)
    freqs = np.array([0.3, 0.5, 0.8, 1.1, 1.7, 2.3, 3.1])
    for k, duration in enumerate((8.0, 6.0), start=1):
        phases = rng.uniform(0, 2 * math.pi, size=(nu, len(freqs)))
        fn = lambda t, a, _p=phases: _multisine(t, ms_amp[a], freqs, _p[a])  # noqa: E731
        runs.append(Run(f"multisine_{k:02d}", "other", duration, zero, _only(range(nu), nu, fn),
                        f"multisine {freqs.tolist()} Hz on all actuators"))  # fmt: skip
    prbs_amp, bits = _amplitudes(rig, mgc, PRBS_SHARE), _prbs_bits(511)
    fn = lambda t, a: prbs_amp[a] * bits[(np.floor(t / PRBS_BIT).astype(int) + 97 * a) % 511]  # noqa: E731
    runs.append(Run("prbs_01", "waveform", 6.0, zero, _only(range(nu), nu, fn),
                    f"PRBS (9-bit LFSR, {PRBS_BIT * 1e3:g} ms bits) on all actuators"))  # fmt: skip
    return [replace(r, split="test" if r.name in TEST_RUNS else "train") for r in runs]


def timestamps_us(duration: float, rng: np.random.Generator, *, regular: bool) -> np.ndarray:
    """Sample times in whole microseconds from 0 to at least ``duration``: the logger's clock."""
    nominal = round(NOMINAL_PERIOD * 1e6)
    count = math.ceil(duration * 1e6 / STEP_RANGE_US[0]) + 1
    if regular:
        steps = np.full(count, nominal)
    else:
        ordinary = rng.normal(nominal, _JITTER_US, size=count)
        outlier = rng.uniform(*STEP_RANGE_US, size=count)
        steps = np.where(rng.uniform(size=count) < _OUTLIER_SHARE, outlier, ordinary)
        steps = np.clip(np.round(steps), *STEP_RANGE_US).astype(np.int64)
    t = np.concatenate([[0], np.cumsum(steps)])
    return t[: int(np.searchsorted(t, round(duration * 1e6))) + 1]


# -- physics -------------------------------------------------------------------------------------
def simulate(
    model: mujoco.MjModel,
    t_us: np.ndarray,
    torque: np.ndarray,
    start: Sequence[float],
    *,
    atan: tuple[str, float, float] | None = None,
) -> np.ndarray:
    """True joint angles (N, nq) at the times ``t_us`` (microseconds) from rest at ``start``.

    ``torque[k]`` (N, nu) is held over [t_k, t_k+1), integrated in ceil(interval / timestep)
    equal steps. ``atan`` = (hinge, F, v0) adds tau = -F (2/pi) atan(qdot / v0) on that hinge,
    evaluated at the start of each step. ``model``'s timestep is restored on return.
    """
    base = float(model.opt.timestep)
    data = mujoco.MjData(model)
    data.qpos[:] = start
    mujoco.mj_forward(model, data)
    dof = None
    if atan is not None:
        dof = int(model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, atan[0])])
    out = np.empty((len(t_us), model.nq))
    out[0] = data.qpos
    try:
        for k in range(len(t_us) - 1):
            interval = (int(t_us[k + 1]) - int(t_us[k])) * 1e-6
            n = max(1, math.ceil(interval / base - 1e-9))
            model.opt.timestep = interval / n
            data.ctrl[:] = torque[k]
            for _ in range(n):
                if dof is not None:
                    data.qfrc_applied[dof] = -atan[1] * (2 / math.pi) * math.atan(data.qvel[dof] / atan[2])
                mujoco.mj_step(model, data)
            out[k + 1] = data.qpos
    finally:
        model.opt.timestep = base
    return out


def measure_angles(q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Encoder readings of true angles ``q``: N(0, ANGLE_NOISE) noise, quantized to a count."""
    count = 2 * math.pi / ENCODER_COUNTS
    return np.round((q + rng.normal(0.0, ANGLE_NOISE, size=q.shape)) / count) * count + 0.0  # no -0


def measure_torques(u: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Driver readings of applied torques ``u``: N(0, TORQUE_NOISE) noise, quantized."""
    noisy = u + rng.normal(0.0, TORQUE_NOISE, size=u.shape)
    return np.round(noisy / TORQUE_RESOLUTION) * TORQUE_RESOLUTION + 0.0  # no -0


# -- files ---------------------------------------------------------------------------------------
def truth_paths(out: str | Path) -> tuple[Path, Path]:
    """(truth TOML, truth MJCF) beside the dataset folder ``out``: ``<out>_truth.toml``/``.xml``."""
    out = Path(out).resolve()
    return out.with_name(out.name + "_truth.toml"), out.with_name(out.name + "_truth.xml")


def column_names(rig: Rig) -> tuple[list[str], list[str]]:
    """Logger column names: ``tau_<hinge>`` per actuator (its own name if two share a hinge), ``q_<joint>``."""
    shared = len(set(rig.driven)) != len(rig.driven)
    inputs = [f"tau_{a if shared else j}" for a, j in zip(rig.actuators, rig.driven, strict=True)]
    return inputs, [f"q_{j}" for j in rig.joints]


def _csv_text(header: Sequence[str], t_us: np.ndarray, tau: np.ndarray, q: np.ndarray) -> str:
    lines = [",".join(header)]
    for k in range(len(t_us)):
        values = [f"{int(t_us[k]) / 1e6:.6f}", *(f"{v:.4f}" for v in tau[k]), *(f"{v:.9f}" for v in q[k])]
        lines.append(",".join(values))
    return "\n".join(lines) + "\n"


def _manifest(out: Path, rig: Rig, runs: Sequence[Run], *, regular: bool, model: Path) -> str:
    inputs, outputs = column_names(rig)
    meta: dict[str, object] = {"name": out.name, "source": "rotpend lab (virtual lab of a torque rig)",
                               "model": model.name}  # fmt: skip
    if regular:
        meta["h"] = NOMINAL_PERIOD
    columns = {
        "time": "time",
        "inputs": dict(zip(inputs, rig.actuators, strict=True)),
        "outputs": dict(zip(outputs, rig.joints, strict=True)),
    }
    rows = [{"name": r.name, "file": f"{r.name}.csv", "kind": r.kind, "split": r.split} for r in runs]
    return toml_text({"dataset": meta, "dataset.columns": columns}, {"experiment": rows})


def _truth_text(out: Path, *, seed: int, model: Path, regular: bool, nominal: mujoco.MjSpec,
                plant: mujoco.MjSpec, factors: Mapping[str, float], hidden: Hidden,
                runs: Sequence[Run]) -> str:  # fmt: skip
    truth_xml = truth_paths(out)[1]
    effects = [{"name": "dry_friction", "joint": j, "value": v, "unit": "N m", "law": "frictionloss"}
               for j, v in hidden.frictionloss.items()]  # fmt: skip
    effects += [{"name": "armature", "joint": j, "value": v, "unit": "kg m^2", "law": "armature"}
                for j, v in hidden.armature.items()]  # fmt: skip
    if hidden.atan is not None:
        joint, force, v0 = hidden.atan
        effects.append({"name": "atan_friction", "joint": joint, "value": force, "unit": "N m", "v0": v0,
                        "law": "tau = -F (2/pi) atan(qdot / v0), applied through qfrc_applied (not in the MJCF)"})  # fmt: skip
    truth = {"seed": seed, "dataset": str(out.resolve()), "nominal_model": str(model.resolve()),
             "model": truth_xml.name, "perturbation": PERTURBATION,
             "timestamps": "regular" if regular else "jittered"}  # fmt: skip
    sensing = {"angle_noise": ANGLE_NOISE, "encoder_counts": ENCODER_COUNTS, "torque_noise": TORQUE_NOISE,
               "torque_resolution": TORQUE_RESOLUTION}  # fmt: skip
    timing = {"nominal_period": NOMINAL_PERIOD, "min_step": STEP_RANGE_US[0] * 1e-6,
              "max_step": STEP_RANGE_US[1] * 1e-6, "regular": regular}  # fmt: skip
    tables: dict[str, Mapping[str, object]] = {
        "truth": truth,
        "factors": dict(factors),
        "parameters": _parameters(plant),
        "nominal": _parameters(nominal),
        "coulomb_equivalent": hidden.coulomb_equivalent(),
        "sensing": sensing,
        "timing": timing,
    }
    starts = [{"name": r.name, "start": list(r.start), "about": r.about} for r in runs]
    return toml_text(tables, {"effect": effects, "run": starts})


def make_rig_dataset(
    out: str | Path,
    *,
    model: str | Path,
    seed: int = 0,
    regular: bool = False,
    hidden: Hidden | None = None,
    progress: bool = False,
) -> Path:
    """Write the lab's dataset of the torque rig ``model`` to folder ``out``, its truth beside it.

    ``regular`` writes steps of exactly NOMINAL_PERIOD instead of the jittered logger's.
    ``hidden`` replaces the default effects (:func:`hidden_effects`). The same arguments give
    byte-identical files. Returns ``out``.
    """
    out, model = Path(out), Path(model)
    nominal = load_spec(model)
    rig = Rig.from_spec(nominal, source=model)
    perturbed, factors = true_plant(nominal, seed=seed)
    hidden = hidden if hidden is not None else hidden_effects(perturbed, rig)
    plant = with_effects(perturbed, hidden)
    physics = compile_spec(plant, source="true plant")
    runs = plan(rig, gravity_torques(physics), seed=seed)
    rng_time, rng_noise = np.random.default_rng([seed, 1]), np.random.default_rng([seed, 2])
    header = ["time", *(c for group in column_names(rig) for c in group)]
    for run in runs:
        t_us = timestamps_us(run.duration, rng_time, regular=regular)
        applied = run.torque(t_us * 1e-6)
        q = simulate(physics, t_us, applied, run.start, atan=hidden.atan)
        text = _csv_text(header, t_us, measure_torques(applied, rng_noise), measure_angles(q, rng_noise))
        atomic_write(out / f"{run.name}.csv", text)
        if progress:
            print(f"lab: {run.name}: {len(t_us)} samples, {run.about}", file=sys.stderr, flush=True)
    atomic_write(out / MANIFEST, _manifest(out, rig, runs, regular=regular, model=model))
    truth_toml, truth_xml = truth_paths(out)
    atomic_write(truth_toml, _truth_text(out, seed=seed, model=model, regular=regular, nominal=nominal,
                                         plant=perturbed, factors=factors, hidden=hidden, runs=runs))  # fmt: skip
    atomic_write(truth_xml, to_xml(plant))
    return out


# -- command line (``rotpend lab --model M`` for a torque rig M) -----------------------------------
def run(args: argparse.Namespace) -> int:
    """``rotpend lab`` on a torque rig: the rotpend lab's ``--effect`` options do not apply."""
    if getattr(args, "effect", None) or getattr(args, "effect_joint", None):
        raise OptionError(f"--effect: {args.model} is a torque rig; its lab hides its own effects "
                          "(identification.rig_lab), --effect is for the shipped rig")  # fmt: skip
    regular = bool(getattr(args, "regular_time", False))
    out = make_rig_dataset(args.out, model=args.model, seed=args.seed, regular=regular, progress=True)
    toml_path, xml_path = truth_paths(out)
    summary = {"dataset": str(out), "truth": str(toml_path), "truth_model": str(xml_path), "seed": args.seed,
               "timestamps": "regular" if regular else "jittered"}  # fmt: skip
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"dataset: {out}\ntruth (do not give it to identification): {toml_path}, {xml_path}")
    return 0
