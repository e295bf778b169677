"""The virtual lab: a seed-like dataset from a "true" plant with hidden effects (``rotpend lab``).

The true plant is the twin's MJCF with every physical parameter moved off nominal by a factor
drawn uniformly from [1 - 5%, 1 + 5%] (numpy ``default_rng(seed)``, so the same seed gives the
same plant and data), plus the requested hidden effects (twin.effects). Sensing is realistic:
the angle goes through the sensor chain of the MJCF (twin.sensors: wrapped affine voltage,
Gaussian voltage noise, ADC quantization) and back through the exact two-point calibration and
unwrapping. The chain's own dead zone is replaced by the ``sensor_deadzone`` effect (none unless
requested), so clean data has no dead zone.

Experiments, as in the seed (3.1, appendix C, Tables 6 and 8):

- 12 free swings of link 2 with theta1 held at -pi, from theta2 = pi/4, -3pi/4 (3 each),
  -5pi/6, 10pi/12, 3pi/4 (2 each), 4 s each;
- 4 motor steps with link 2 held to link 1 (u = +0.05, -0.05, +0.1, -0.1 from t = 0.5 s), 4 s
  each, theta2 held at 0, pi, pi, 0: stretched out the rigid body has J = P1 + P2 + 2 P3 and
  G = g1 + g2, folded back J = P1 + P2 - 2 P3 and G = g1 - g2, so the gravity torque of the two
  holds tells g2, the scale of link 2, which the swings (ratios only) and the light coupling of
  link 2 to the heavily damped link 1 hardly fix (95 % interval +-2.5 % with theta2 = 0 alone,
  +-0.8 % with both; small, long steps let gravity act over a larger turn of link 1);
- 13 unconstrained runs from down-down: 3 chirps, 3 sines, 3 sine ramps, 3 square waveforms and
  one random-switching waveform (``waveform_04``: a full-scale PRBS, +-1 switching at the 5 ms
  sample rate, :func:`prbs`, as a lab runs to separate the motor lag tau_e ~ 10 ms from the link-1
  time constant J/b1 ~ 2.5 ms: with the slow runs alone (< 5 Hz) only their sum is well
  determined, P1 and tau_e correlate at rho = -0.998; with the PRBS the 95 % interval of P1 is
  +-1 %, of tau_e +-0.2 %), the others |u| <= 0.25, 4 s each;
- one closed-loop record at up-up: 10 s of the LQR (twin.controllers.make_controller("lqr")
  designed on the true parameters) in the 5 ms loop (twin.loop.run_loop), stored with
  ``controller = { name = "lqr" }`` so it can be re-simulated with the controller in the loop.
  The controller sees the realistic readings; its commands are the recorded u.

Splits: every third run of each kind is a test run (identification.dataset's rule), written out.

The truth is written BESIDE the dataset folder, never inside it: for ``--out DIR`` it is
``DIR_truth.toml`` (seed, parameters, identifiable combinations, effects, sensing) and
``DIR_truth.xml`` (the true plant's MJCF with its effects; loads in plain mujoco). load_dataset
reads only DIR/dataset.toml and the files it names.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np

from identification.dataset import toml_text, write_dataset
from identification.experiments import (
    Experiment,
    apply_input_effects,
    apply_measurement_effects,
    compile_for,
    predict,
)
from twin import signals
from twin.cli import random_seed
from twin.effects import EFFECTS, add_effect, effects_present
from twin.errors import ModelError, OptionError
from twin.files import atomic_write
from twin.model import JOINTS, Twin, load_spec
from twin.parameters import read_parameters, write_parameters
from twin.sensors import SensorChain, Unwrapper, sensor_chain_from_model, voltage

H = signals.SAMPLE_PERIOD
PERTURBATION = 0.05  # relative half-width of the parameter perturbation
_PERTURBED = ("l1", "m1", "c1", "I1", "b1", "m2", "c2", "I2", "b2", "km", "tau_e")
SWING_STARTS = (
    (math.pi / 4, 3),
    (-3 * math.pi / 4, 3),
    (-5 * math.pi / 6, 2),
    (10 * math.pi / 12, 2),
    (3 * math.pi / 4, 2),
)
SWING_DURATION = 4.0
STEP_AMPLITUDES = (0.05, -0.05, 0.1, -0.1)
STEP_HOLDS = (0.0, math.pi, math.pi, 0.0)  # theta2 held at: link 2 stretched out along link 1, or folded back
STEP_DURATION = 4.0
FREE_DURATION = 4.0
CLOSED_LOOP_DURATION = 10.0
CLOSED_LOOP_START = (0.0, 0.0, 0.05, -0.05, 0.0)  # x0 = (dtheta1, dtheta2, theta1, theta2, T)
DOWN_DOWN = (-math.pi, 0.0)
PRBS_AMPLITUDE = 1.0  # full-scale command of the random-switching waveform (waveform_04)
_PRBS_TAPS = (9, 5)  # x^9 + x^5 + 1: maximum-length sequence of period 511 bits


def prbs(t: np.ndarray, *, amplitude: float = PRBS_AMPLITUDE) -> np.ndarray:
    """Pseudo-random binary sequence +-amplitude switching at every sample (period 511 samples).

    Maximum-length 9-bit LFSR from the all-ones state, so it is the same in every dataset. Its
    spectrum is flat up to ~1/(2 h) = 100 Hz: it excites the motor lag tau_e (~10 ms) and the
    link-1 time constant J/b1 (~2.5 ms) separately, which the slow chirps, sines and square waves
    (< 5 Hz) only excite through their sum.
    """
    n, (a, b) = len(t), _PRBS_TAPS
    state = [1] * a
    bits = np.empty(n)
    for k in range(n):
        bits[k] = state[-1]
        state = [state[a - 1] ^ state[b - 1], *state[:-1]]
    return amplitude * (2 * bits - 1)


def _progress(message: str, enabled: bool) -> None:
    if enabled:
        print(f"lab: {message}", file=sys.stderr, flush=True)


def true_plant(spec: mujoco.MjSpec, *, seed: int) -> mujoco.MjSpec:
    """Copy of ``spec`` with every parameter scaled by U(1 - 5%, 1 + 5%) from ``default_rng(seed)``."""
    out = spec.copy()
    nominal = read_parameters(out)
    rng = np.random.default_rng(seed)
    factors = 1.0 + rng.uniform(-PERTURBATION, PERTURBATION, size=len(_PERTURBED))
    moved = replace(nominal, **{k: getattr(nominal, k) * f for k, f in zip(_PERTURBED, factors, strict=True)})
    write_parameters(out, moved)
    return out


def _plan() -> list[tuple[Experiment, dict[str, tuple[float, float]]]]:
    """The open-loop experiments (with zero placeholders for y) and their true initial states."""
    runs: list[tuple[Experiment, dict[str, tuple[float, float]]]] = []
    k = 0
    t = signals.time_grid(SWING_DURATION)
    for start, count in SWING_STARTS:
        for _ in range(count):
            k += 1
            exp = Experiment(
                name=f"swing_{k:02d}",
                kind="free_swing",
                t=t,
                u=np.zeros((len(t), 1)),
                y=np.tile([-math.pi, start], (len(t), 1)),
                fixed={"theta1": -math.pi},
            )
            runs.append((exp, {"theta2": (start, 0.0)}))
    t = signals.time_grid(STEP_DURATION)
    for i, (amplitude, hold) in enumerate(zip(STEP_AMPLITUDES, STEP_HOLDS, strict=True), start=1):
        u = signals.step(t, amplitude=amplitude, t0=0.5)
        exp = Experiment(
            name=f"step_{i:02d}",
            kind="step",
            t=t,
            u=u[:, None],
            y=np.tile([-math.pi, hold], (len(t), 1)),
            fixed={"theta2": hold},
        )
        runs.append((exp, {"theta1": (-math.pi, 0.0)}))
    t = signals.time_grid(FREE_DURATION)
    free = [
        ("chirp", signals.chirp, [dict(amplitude=0.15, f0=0.2, f1=3.0), dict(amplitude=0.1, f0=0.5, f1=5.0),
                                  dict(amplitude=0.2, f0=0.1, f1=2.0)]),
        ("sine", signals.sine, [dict(amplitude=0.15, frequency=0.8), dict(amplitude=0.1, frequency=1.7),
                                dict(amplitude=0.2, frequency=0.4)]),
        ("sine_ramp", signals.sine_ramp, [dict(amplitude=0.25, frequency=1.0), dict(amplitude=0.2, frequency=0.6),
                                          dict(amplitude=0.15, frequency=2.0)]),
        ("waveform", signals.waveform, [dict(amplitude=0.1, frequency=0.5), dict(amplitude=0.15, frequency=1.0),
                                        dict(amplitude=0.05, frequency=0.25)]),
        ("waveform", prbs, [dict(amplitude=PRBS_AMPLITUDE)]),
    ]  # fmt: skip
    counts: dict[str, int] = {}
    for kind, fn, settings in free:
        for kw in settings:
            counts[kind] = counts.get(kind, 0) + 1
            u = fn(t, **kw)
            exp = Experiment(
                name=f"{kind}_{counts[kind]:02d}", kind=kind, t=t, u=u[:, None], y=np.tile(DOWN_DOWN, (len(t), 1))
            )
            runs.append((exp, {"theta1": (DOWN_DOWN[0], 0.0), "theta2": (DOWN_DOWN[1], 0.0)}))
    return runs


def _split_runs(runs: list[Experiment]) -> list[Experiment]:
    counts: dict[str, int] = {}
    out = []
    for exp in runs:
        counts[exp.kind] = counts.get(exp.kind, 0) + 1
        out.append(replace(exp, split="test" if counts[exp.kind] % 3 == 0 else "train"))
    return out


def _sensing(model: mujoco.MjModel, joint: str) -> SensorChain:
    """The lab's sensor for ``joint``: the MJCF chain without its dead zone (that is an effect)."""
    return replace(sensor_chain_from_model(model, joint), deadzone=None)


def _read(chain: SensorChain, theta: np.ndarray, *, rng: np.random.Generator, initial: float) -> np.ndarray:
    """Realistic reading of true angles ``theta`` (N,): voltage with noise and ADC, calibrated back."""
    unwrap = Unwrapper(chain.gamma0, chain.gamma1, vmax=chain.vmax, initial=initial)
    return np.array([unwrap.update(v) for v in voltage(chain, theta, rng=rng)])


class _LabController:
    """Wraps the LQR: it sees realistic readings of the true angles; commands are recorded."""

    def __init__(self, inner: object, model: mujoco.MjModel, chains: list[SensorChain], rng: np.random.Generator,
                 start: np.ndarray) -> None:  # fmt: skip
        self.inner = inner
        self.model = model
        self.rng = rng
        self.unwrappers = [Unwrapper(c.gamma0, c.gamma1, vmax=c.vmax, initial=float(s)) for c, s in
                           zip(chains, start, strict=True)]  # fmt: skip
        self.chains = chains
        self.y: list[np.ndarray] = []
        self.u: list[float] = []
        self.name = getattr(inner, "name", "lqr")

    def reset(self) -> None:
        self.inner.reset()

    def step(self, t: float, y: np.ndarray) -> float:
        reading = np.empty(len(JOINTS))
        for i, joint in enumerate(JOINTS):
            seen = apply_measurement_effects(self.model, joint, np.array([y[i]]))
            reading[i] = self.unwrappers[i].update(voltage(self.chains[i], seen, rng=self.rng)[0])
        command = float(np.clip(self.inner.step(t, reading), -1.0, 1.0))
        self.y.append(reading)
        self.u.append(command)
        return float(apply_input_effects(self.model, "motor", np.array([command]))[0])

    def internals(self) -> dict[str, float]:
        return {}

    def settings(self) -> dict[str, object]:
        return self.inner.settings()


def _closed_loop(
    design_spec: mujoco.MjSpec, plant_spec: mujoco.MjSpec, rng: np.random.Generator
) -> Experiment:
    from twin.controllers import make_controller
    from twin.loop import run_loop

    twin = Twin.from_spec(plant_spec, source="true plant")
    chains = [_sensing(twin.model, j) for j in JOINTS]
    x0 = np.array(CLOSED_LOOP_START)
    controller = _LabController(make_controller("lqr", design_spec), twin.model, chains, rng, x0[2:4])
    result = run_loop(twin, controller, x0=x0, duration=CLOSED_LOOP_DURATION, h=H)
    n = len(result.t)
    return Experiment(
        name="closed_loop_01",
        kind="closed_loop",
        t=result.t,
        u=np.array(controller.u[:n])[:, None],
        y=np.array(controller.y[:n]),
        controller={"name": "lqr"},
    )


def _parse_effects(
    effects: Mapping[str, float] | None, joints: Mapping[str, str] | None
) -> list[tuple[str, str, float]]:
    out = []
    joints = dict(joints or {})
    for name in joints:
        if name not in (effects or {}):
            raise ModelError(f"--effect-joint {name}: no --effect {name}=VALUE given")
    for name, value in (effects or {}).items():
        if name not in EFFECTS:
            raise ModelError(f"unknown effect {name!r}: known are {', '.join(EFFECTS)}")
        out.append((name, joints.get(name, EFFECTS[name].default_joint), float(value)))
    return out


def _hide_shapes(plant: mujoco.MjSpec, shapes: Mapping[str, float] | None,
                 hidden: list[tuple[str, str, float]]) -> list[tuple[str, str, float]]:  # fmt: skip
    """Set each shape "effect.name" of ``shapes`` on its hidden effect's place in ``plant`` (at a
    finer timestep when the value needs one); the (label, place, value) set."""
    from twin.shapes import set_shape, shape_of, timestep_for, with_timestep

    out = []
    places = {n: j for n, j, _ in hidden}
    for label, value in (shapes or {}).items():
        effect, _, name = label.partition(".")
        shape = shape_of(effect, name)
        if effect not in places:
            raise ModelError(f"--shape {label}: no --effect {effect}=VALUE hidden")
        joint = places[effect]
        h = timestep_for(plant, shape, float(value), joint=joint)
        if h < float(plant.option.timestep):
            with_timestep(plant, h)
        set_shape(plant, shape, float(value), joint=joint)
        out.append((label, joint, float(value)))
    return out


def truth_paths(out: str | Path) -> tuple[Path, Path]:
    """(truth TOML, truth MJCF) beside the dataset folder ``out``: ``<out>_truth.toml``/``.xml``."""
    out = Path(out).resolve()
    return out.with_name(out.name + "_truth.toml"), out.with_name(out.name + "_truth.xml")


def make_lab_dataset(
    out: str | Path,
    *,
    effects: Mapping[str, float] | None = None,
    effect_joints: Mapping[str, str] | None = None,
    seed: int = 0,
    model: str | Path | None = None,
    progress: bool = False,
    shapes: Mapping[str, float] | None = None,
) -> Path:
    """Write a virtual-lab dataset to folder ``out`` and its truth beside it; returns ``out``.

    ``effects`` maps effect names (twin.effects.EFFECTS) to their size, ``effect_joints`` names
    the joint (or actuator) of an effect when not its default, ``shapes`` maps a hidden effect's
    shape ("backlash.rotor", twin.shapes) to its value (the plant then runs at the timestep the
    shape needs, twin.shapes.timestep_for). ``seed`` fixes the plant and the noise: the same
    arguments give byte-identical files. ``model`` is the nominal MJCF.
    """
    out = Path(out)
    nominal = load_spec(model)
    hidden = _parse_effects(effects, effect_joints)
    plant = true_plant(nominal, seed=seed)
    design = plant.copy()
    for name, joint, value in hidden:
        add_effect(plant, name, value, joint=joint)
    shaped = _hide_shapes(plant, shapes, hidden)
    rng = np.random.default_rng([seed, 1])
    runs = _plan()
    _progress(f"true plant (seed {seed}); {len(runs) + 1} experiments; effects: "
              f"{', '.join(f'{n}[{j}]={v:g}' for n, j, v in hidden) or 'none'}", progress)  # fmt: skip
    groups: dict[tuple[tuple[str, float], ...], list[int]] = {}
    for i, (exp, _) in enumerate(runs):
        groups.setdefault(tuple(sorted(exp.fixed.items())), []).append(i)
    simulated: list[np.ndarray | None] = [None] * len(runs)
    for indices in groups.values():
        first = runs[indices[0]][0]
        compiled = compile_for(plant, first)
        ys = predict(
            compiled, [runs[i][0] for i in indices], initial=[runs[i][1] for i in indices], nthread=2
        )
        for i, y in zip(indices, ys, strict=True):
            simulated[i] = y
        _progress(f"simulated {len(indices)} run(s) of kind {first.kind}", progress)
    plant_model = compile_spec_checked(plant)
    chains = {j: _sensing(plant_model, j) for j in JOINTS}
    experiments = []
    for (exp, init), y_true in zip(runs, simulated, strict=True):
        y = np.array(y_true)
        for col, joint in enumerate(exp.outputs):
            if joint in exp.fixed:
                continue
            y[:, col] = _read(chains[joint], y_true[:, col], rng=rng, initial=init[joint][0])
        experiments.append(replace(exp, y=y))
    _progress("closed-loop LQR record at up-up", progress)
    experiments.append(_closed_loop(design, plant, rng))
    experiments = _split_runs(experiments)
    write_dataset(
        out, experiments, metadata={"name": out.name, "source": "rotpend lab (virtual lab)", "h": H}
    )
    _write_truth(out, plant, nominal, seed=seed, hidden=hidden, chains=chains, shapes=shaped)
    _progress(
        f"wrote {len(experiments)} experiments to {out}; truth beside it: {truth_paths(out)[0].name}",
        progress,
    )
    return out


def compile_spec_checked(spec: mujoco.MjSpec) -> mujoco.MjModel:
    from twin.model import compile_spec

    return compile_spec(spec, source="true plant")


def _write_truth(
    out: Path,
    plant: mujoco.MjSpec,
    nominal: mujoco.MjSpec,
    *,
    seed: int,
    hidden: list[tuple[str, str, float]],
    chains: Mapping[str, SensorChain],
    shapes: Sequence[tuple[str, str, float]] = (),
) -> None:
    toml_path, xml_path = truth_paths(out)
    rigid = plant.copy()  # the backlash rotor's inertia back on link 1: the combinations a fit sees
    for name, joint, _ in hidden:
        if name == "backlash":
            add_effect(rigid, "backlash", 0.0, joint=joint)
    params = read_parameters(rigid)
    base = read_parameters(nominal)
    tables: dict[str, dict[str, object]] = {
        "truth": {
            "seed": seed,
            "dataset": str(Path(out).resolve()),
            "model": xml_path.name,
            "perturbation": PERTURBATION,
        },
        "parameters": {k: float(v) for k, v in params.as_dict().items()},
        "nominal": {k: float(v) for k, v in base.as_dict().items()},
        "identifiable": {k: float(v) for k, v in params.identifiable().as_dict().items()},
        "sensing": {
            j: {"gamma0": c.gamma0, "gamma1": c.gamma1, "vmax": c.vmax, "noise": c.noise, "bits": c.bits or 0}
            for j, c in chains.items()
        },
    }
    rows = [{"name": n, "joint": j, "value": v, "unit": EFFECTS[n].unit} for n, j, v in hidden]
    if shapes:
        tables["truth"]["shapes"] = {f"{label}@{j}": v for label, j, v in shapes}
        tables["truth"]["timestep"] = float(plant.option.timestep)
    if any(n == "backlash" for n, _, _ in hidden):
        tables["truth"]["note"] = (
            "backlash moves a rotor share of I1 into armature on theta1 (twin.effects); [parameters] and "
            "[identifiable] give the link and rotor together, as with the gap closed"
        )
    atomic_write(toml_path, toml_text(tables, {"effect": rows}))
    atomic_write(xml_path, plant.to_xml())
    mujoco.MjModel.from_xml_path(str(xml_path))  # the truth loads in plain mujoco
    present = {(n, j) for n, j, _ in effects_present(mujoco.MjSpec.from_file(str(xml_path)))}
    missing = [(n, j) for n, j, v in hidden if v != 0 and (n, j) not in present]
    if missing:
        raise ModelError(f"truth model lost effect(s) {missing}")


# -- command line -----------------------------------------------------------------------------------
def _pairs(items: list[str] | None, what: str) -> dict[str, str]:
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep or not name or not value:
            raise OptionError(f"{what} {item!r}: expected NAME=VALUE")
        out[name.strip()] = value.strip()
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", required=True, type=Path, help="dataset folder to write (truth goes beside it)"
    )
    parser.add_argument(
        "--effect",
        action="append",
        metavar="NAME=VALUE",
        help=f"hide an effect of this size in the plant (repeatable); names: {', '.join(EFFECTS)}",
    )
    parser.add_argument(
        "--effect-joint", action="append", metavar="NAME=JOINT", help="put effect NAME on JOINT (or actuator)"
    )
    parser.add_argument("--shape", action="append", metavar="EFFECT.NAME=VALUE",
                        help="a hidden effect's shape (repeatable; twin.shapes): backlash.rotor=KG_M2, the "
                        "inertia on the motor side of the play; static_friction.stribeck=RAD_S; "
                        "static_friction.deflection=RAD, the bristles' deflection at breakaway")  # fmt: skip
    parser.add_argument("--seed", type=random_seed, default=0, help="plant and noise seed (default 0)")
    parser.add_argument("--model", type=Path, default=None,
                        help="nominal MJCF (default: the shipped twin); a rig driven by torque sources only "
                        "gets the torque-rig lab (identification.rig_lab)")  # fmt: skip
    parser.add_argument("--regular-time", action="store_true",
                        help="torque-rig lab: samples exactly 5 ms apart instead of a jittering logger's "
                        "(the shipped rig's lab is always regular)")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")


def run(args: argparse.Namespace) -> int:
    if args.model is not None:
        from identification import rig_lab

        if rig_lab.is_torque_rig(load_spec(args.model)):
            return rig_lab.run(args)
    raw = _pairs(args.effect, "--effect")
    effects = {}
    for name, text in raw.items():
        try:
            effects[name] = float(text)
        except ValueError:
            raise OptionError(f"--effect {name}={text}: value must be a number") from None
    joints = _pairs(args.effect_joint, "--effect-joint")
    shapes = {}
    for name, text in _pairs(args.shape, "--shape").items():
        try:
            shapes[name] = float(text)
        except ValueError:
            raise OptionError(f"--shape {name}={text}: value must be a number") from None
    out = make_lab_dataset(args.out, effects=effects, effect_joints=joints, seed=args.seed, model=args.model,
                           progress=True, shapes=shapes)  # fmt: skip
    toml_path, xml_path = truth_paths(out)
    summary = {"dataset": str(out), "truth": str(toml_path), "truth_model": str(xml_path), "seed": args.seed,
               "effects": effects}  # fmt: skip
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"dataset: {out}\ntruth (do not give it to identification): {toml_path}, {xml_path}")
    return 0
