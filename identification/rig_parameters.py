"""Physical fit parameters of any hinge chain, with priors from the MJCF's own (published) values.

The rotpend's nine combinations (twin.parameters) need its layout and names. For any other tree of
hinges this module reads, by element name, what a rig's MJCF states and what angle data can move:

- per body with an explicit ``<inertial>``, a hinge of its own and a child body along the link: the
  link's length ``length@B`` (the distance from its hinge to the child's, along the link);
- per body with an explicit ``<inertial>`` and a hinge of its own: its mass ``mass@B``, the offset
  of its centre of mass along the body's link direction ``com@B`` (from its hinge towards its first
  child, or towards the centre of mass on an end link) and its inertia about the hinge axis through
  the centre of mass ``inertia@B`` (written as a scale of the whole inertia tensor, which keeps it
  physical);
- per hinge: its viscous damping ``damping@J`` (>= 0);
- per actuator, by type: a torque source (no dynamics, fixed gain, no bias: the torque is the
  measured input) has none; a filtered motor (dyntype filter / filterexact) has its gain
  ``gain@A`` and time constant ``tau@A``.

Each carries a Gaussian prior (identification.fitting.Prior) centred on the reference MJCF's value
with the widths of :class:`PriorWidths`. Within a link (m, c, I) cannot be told apart from angle
data, only their combinations (m c, m c^2 + I, ...): the posterior correlations show it
(:func:`not_separable`) and the prior decides the split. Joints named ``*_backlash`` belong to the
backlash effect (twin.effects), not to the rig, and are skipped.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from identification.fitting import FitParameter, FitResult, Prior
from twin.errors import ModelError, ParameterError
from twin.model import BACKLASH_SUFFIX, compile_spec

LENGTH_SD = 0.02  # relative: a link length measured with a rule or from CAD is good to about 2 % (1-2 mm)
MASS_SD = 0.10  # relative: a CAD or published link mass is good to about 10 % (fasteners, cables, paint)
COM_SD = 0.10  # of the link length: CAD puts the centre of mass within a tenth of the link
INERTIA_SD = 0.10  # relative: CAD inertias carry the mass error and the shape simplification, ~10 %
DAMPING_SD = 1.0  # relative: a bearing's viscous damping is a guess to within a factor ~2 (weak prior)
GAIN_SD = 0.10  # relative: a datasheet torque constant (and gear ratio) is good to about 10 %
TIME_CONSTANT_SD = 0.30  # relative: a datasheet electrical time constant; the driver's own filter adds to it
NOT_SEPARABLE = 0.95  # |posterior correlation| above which the data do not tell two parameters apart
_SPAN = 10.0  # bounds of a positive parameter: [value / span, value * span]
_DAMPING_TIME = 1.0  # s: scale of a damping that is 0 in the MJCF, b = (inertia the hinge sees) / 1 s


@dataclass(frozen=True)
class PriorWidths:
    """Prior standard deviations, relative to each value (``com``: relative to the link length)."""

    length: float = LENGTH_SD
    mass: float = MASS_SD
    com: float = COM_SD
    inertia: float = INERTIA_SD
    damping: float = DAMPING_SD
    gain: float = GAIN_SD
    time_constant: float = TIME_CONSTANT_SD

    def __post_init__(self) -> None:
        for name, v in self.__dict__.items():
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ParameterError(f"prior width {name} = {v!r}: must be a finite number > 0")


DEFAULT_PRIORS = PriorWidths()


def in_rotpend_form(spec: mujoco.MjSpec) -> bool:
    """Whether ``spec`` has the rotpend's layout (twin.parameters reads its nine combinations)."""
    from twin.parameters import read_parameters

    try:
        read_parameters(spec)
    except (ModelError, ParameterError):
        return False
    return True


# -- reading the chain ------------------------------------------------------------------------------


def _hinges(body: mujoco.MjsBody) -> list[mujoco.MjsJoint]:
    return [j for j in body.joints
            if j.type == mujoco.mjtJoint.mjJNT_HINGE and not j.name.endswith(BACKLASH_SUFFIX)]  # fmt: skip


def _link_bodies(spec: mujoco.MjSpec) -> list[mujoco.MjsBody]:
    """Named bodies with an explicit inertial of positive mass and a hinge of their own."""
    return [b for b in spec.bodies
            if b.name and b.explicitinertial and b.mass > 0 and _hinges(b)]  # fmt: skip


def _direction(body: mujoco.MjsBody) -> tuple[np.ndarray, float] | None:
    """Unit link direction in the body frame and the link length, from the body's first hinge."""
    anchor = np.asarray(_hinges(body)[0].pos, dtype=float)
    for child in body.bodies:
        v = np.asarray(child.pos, dtype=float) - anchor
        if np.linalg.norm(v) > 0:
            return v / np.linalg.norm(v), float(np.linalg.norm(v))
    v = np.asarray(body.ipos, dtype=float) - anchor
    n = float(np.linalg.norm(v))
    return (v / n, n) if n > 0 else None


def _com(body: mujoco.MjsBody, direction: np.ndarray) -> float:
    anchor = np.asarray(_hinges(body)[0].pos, dtype=float)
    return float((np.asarray(body.ipos, dtype=float) - anchor) @ direction)


def _tensor(body: mujoco.MjsBody) -> np.ndarray:
    """The inertia tensor about the centre of mass in the body frame (full or diagonal + iquat)."""
    full = np.asarray(body.fullinertia, dtype=float)
    if np.isfinite(full[0]):
        xx, yy, zz, xy, xz, yz = full
        return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    q = np.asarray(body.iquat, dtype=float)
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, q / np.linalg.norm(q))
    R = rot.reshape(3, 3)
    return R @ np.diag(np.asarray(body.inertia, dtype=float)) @ R.T


def _axis_inertia(body: mujoco.MjsBody) -> float:
    a = np.asarray(_hinges(body)[0].axis, dtype=float)
    a = a / np.linalg.norm(a)
    return float(a @ _tensor(body) @ a)


def actuator_kind(actuator: mujoco.MjsActuator) -> str:
    """"torque" (the command is the joint torque), "filtered" (a first-order filtered motor) or "other"."""
    plain = actuator.gaintype == mujoco.mjtGain.mjGAIN_FIXED and actuator.biastype == mujoco.mjtBias.mjBIAS_NONE
    if plain and actuator.dyntype == mujoco.mjtDyn.mjDYN_NONE:
        return "torque"
    if plain and actuator.dyntype in (mujoco.mjtDyn.mjDYN_FILTER, mujoco.mjtDyn.mjDYN_FILTEREXACT):
        return "filtered"
    return "other"


# -- writers by element name ------------------------------------------------------------------------


def _body(spec: mujoco.MjSpec, name: str) -> mujoco.MjsBody:
    body = spec.body(name)
    if body is None:
        raise ModelError(f"model has no body {name!r}")
    return body


def _set_mass(name: str) -> Callable[[mujoco.MjSpec, float], None]:
    def apply(spec: mujoco.MjSpec, value: float) -> None:
        _body(spec, name).mass = float(value)

    return apply


def _set_com(name: str, direction: np.ndarray) -> Callable[[mujoco.MjSpec, float], None]:
    def apply(spec: mujoco.MjSpec, value: float) -> None:
        body = _body(spec, name)
        body.ipos = np.asarray(body.ipos, dtype=float) + (float(value) - _com(body, direction)) * direction

    return apply


def _child(body: mujoco.MjsBody) -> mujoco.MjsBody | None:
    """The first child body off the body's first hinge: the next link of the chain."""
    anchor = np.asarray(_hinges(body)[0].pos, dtype=float)
    for child in body.bodies:
        if np.linalg.norm(np.asarray(child.pos, dtype=float) - anchor) > 0:
            return child
    return None


def _set_length(name: str) -> Callable[[mujoco.MjSpec, float], None]:
    def apply(spec: mujoco.MjSpec, value: float) -> None:
        body = _body(spec, name)
        anchor = np.asarray(_hinges(body)[0].pos, dtype=float)
        child = _child(body)
        v = np.asarray(child.pos, dtype=float) - anchor
        child.pos = anchor + v * (float(value) / float(np.linalg.norm(v)))

    return apply


def _set_inertia(name: str) -> Callable[[mujoco.MjSpec, float], None]:
    def apply(spec: mujoco.MjSpec, value: float) -> None:
        body = _body(spec, name)
        k = float(value) / _axis_inertia(body)
        full = np.asarray(body.fullinertia, dtype=float)
        if np.isfinite(full[0]):
            body.fullinertia = full * k
        else:
            body.inertia = np.asarray(body.inertia, dtype=float) * k

    return apply


def _set_damping(name: str) -> Callable[[mujoco.MjSpec, float], None]:
    def apply(spec: mujoco.MjSpec, value: float) -> None:
        joint = spec.joint(name)
        if joint is None:
            raise ModelError(f"model has no joint {name!r}")
        damping = list(joint.damping)
        damping[0] = float(value)
        joint.damping = damping

    return apply


def _set_actuator(name: str, field: str) -> Callable[[mujoco.MjSpec, float], None]:
    def apply(spec: mujoco.MjSpec, value: float) -> None:
        act = spec.actuator(name)
        if act is None:
            raise ModelError(f"model has no actuator {name!r}")
        prm = list(getattr(act, field))
        prm[0] = float(value)
        setattr(act, field, prm)

    return apply


# -- the parameters ---------------------------------------------------------------------------------


def _positive(name: str, value: float, reference: float, rel: float | None, unit: str,
              apply: Callable[[mujoco.MjSpec, float], None]) -> FitParameter:  # fmt: skip
    lo, hi = min(value, reference) / _SPAN, max(value, reference) * _SPAN
    prior = Prior(reference, rel * reference) if rel is not None else None
    return FitParameter(name, value, lo, hi, reference, apply, unit, prior=prior)


def _body_parameters(body: mujoco.MjsBody, ref: mujoco.MjsBody, widths: PriorWidths | None) -> list[FitParameter]:
    name = body.name
    out = [_positive(f"mass@{name}", float(body.mass), float(ref.mass), widths and widths.mass, "kg",
                     _set_mass(name))]  # fmt: skip
    link = _direction(ref)
    child, ref_child = _child(body), _child(ref)
    if child is not None and ref_child is not None and child.name and child.name == ref_child.name:
        anchor, ref_anchor = (np.asarray(_hinges(b)[0].pos, dtype=float) for b in (body, ref))
        own = float(np.linalg.norm(np.asarray(child.pos, dtype=float) - anchor))
        published = float(np.linalg.norm(np.asarray(ref_child.pos, dtype=float) - ref_anchor))
        out.append(_positive(f"length@{name}", own, published, widths and widths.length, "m", _set_length(name)))
    if link is not None:
        d, length = link
        c, c_ref = _com(body, d), _com(ref, d)
        prior = Prior(c_ref, widths.com * length) if widths is not None else None
        lo, hi = min(c, c_ref) - 2 * length, max(c, c_ref) + 2 * length
        out.append(FitParameter(f"com@{name}", c, lo, hi, length * (widths.com if widths else COM_SD),
                                _set_com(name, d), "m", prior=prior))  # fmt: skip
    i_ref = _axis_inertia(ref)
    if i_ref > 0:
        out.append(_positive(f"inertia@{name}", _axis_inertia(body), i_ref, widths and widths.inertia, "kg m^2",
                             _set_inertia(name)))  # fmt: skip
    return out


def _seen_inertia(spec: mujoco.MjSpec) -> dict[str, float]:
    """The inertia each hinge sees at qpos0 (diagonal of the joint-space mass matrix), by name."""
    model = compile_spec(spec, source=spec.modelname or "<spec>")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    return {model.joint(j).name: float(M[model.jnt_dofadr[j], model.jnt_dofadr[j]]) for j in range(model.njnt)}


def _damping_parameter(joint: mujoco.MjsJoint, ref: mujoco.MjsJoint, seen: float,
                       widths: PriorWidths | None) -> FitParameter:  # fmt: skip
    value, b_ref = float(joint.damping[0]), float(ref.damping[0])
    scale = b_ref if b_ref > 0 else seen / _DAMPING_TIME
    prior = Prior(b_ref, widths.damping * b_ref) if widths is not None and b_ref > 0 else None
    upper = 100.0 * max(value, b_ref, scale)
    return FitParameter(f"damping@{joint.name}", value, 0.0, upper, scale, _set_damping(joint.name), "N m s/rad",
                        prior=prior)  # fmt: skip


def rig_fit_parameters(
    spec: mujoco.MjSpec,
    *,
    priors: PriorWidths | None = DEFAULT_PRIORS,
    reference: mujoco.MjSpec | None = None,
) -> list[FitParameter]:
    """The physical parameters of ``spec``'s hinge chain (module docstring), starting at ``spec``'s
    values, with priors centred on ``reference``'s (default: ``spec``'s own, the published values)
    of the widths ``priors`` (None: no priors). Elements are found by name in both specs."""
    ref = reference if reference is not None else spec
    out: list[FitParameter] = []
    for body in _link_bodies(spec):
        out += _body_parameters(body, _body(ref, body.name), priors)
    seen = _seen_inertia(spec)
    for body in spec.bodies:
        for joint in _hinges(body):
            if joint.name and joint.name in seen:
                rj = ref.joint(joint.name)
                out.append(_damping_parameter(joint, rj if rj is not None else joint, seen[joint.name], priors))
    for act in spec.actuators:
        if not act.name or actuator_kind(act) != "filtered":
            continue
        ra = ref.actuator(act.name) or act
        out.append(_positive(f"gain@{act.name}", float(act.gainprm[0]), float(ra.gainprm[0]),
                             priors and priors.gain, "N m", _set_actuator(act.name, "gainprm")))  # fmt: skip
        out.append(_positive(f"tau@{act.name}", float(act.dynprm[0]), float(ra.dynprm[0]),
                             priors and priors.time_constant, "s", _set_actuator(act.name, "dynprm")))  # fmt: skip
    return out


# -- the posterior ----------------------------------------------------------------------------------


def at_bound(parameter: FitParameter, value: float) -> str:
    """"lower" / "upper" when ``value`` sits on that bound (within 1e-6 of its scale), else ""."""
    tol = 1e-6 * parameter.scale
    if value <= parameter.lower + tol:
        return "lower"
    if value >= parameter.upper - tol:
        return "upper"
    return ""


def not_separable(result: FitResult, threshold: float = NOT_SEPARABLE) -> list[tuple[str, str, float]]:
    """Pairs whose posterior |correlation| exceeds ``threshold``: the data fix a combination of
    them, not each; their split is the prior's."""
    return result.strong_correlations(threshold)


def posterior_rows(result: FitResult, parameters: Sequence[FitParameter]) -> list[dict[str, object]]:
    """Per parameter: value, unit, prior mean and sd, z-score, 95 % interval, bound it sits on."""
    rows = []
    for p in parameters:
        v = result.values[p.name]
        lo, hi = result.intervals[p.name]
        rows.append({"name": p.name, "unit": p.unit, "value": v, "start": p.value,
                     "prior_mean": p.prior.mean if p.prior else None, "prior_sd": p.prior.sd if p.prior else None,
                     "z": result.prior_z.get(p.name), "interval95": [lo, hi], "at_bound": at_bound(p, v) or None})  # fmt: skip
    return rows


def format_posterior(result: FitResult, parameters: Sequence[FitParameter]) -> list[str]:
    """The parameter table and the pairs the data cannot separate, as text lines."""
    lines = [f"  {'parameter':24s} {'value':>12s} {'prior':>22s} {'z':>6s}   {'95% interval':27s} unit"]
    for row in posterior_rows(result, parameters):
        prior = f"{row['prior_mean']:.4g} +/- {row['prior_sd']:.2g}" if row["prior_mean"] is not None else "none"
        z = f"{row['z']:+.2f}" if row["z"] is not None else ""
        lo, hi = row["interval95"]  # type: ignore[misc]
        ci = f"[{lo:.5g}, {hi:.5g}]" if math.isfinite(lo) else "not computed"
        mark = f"   AT {row['at_bound'].upper()} BOUND" if row["at_bound"] else ""  # type: ignore[union-attr]
        lines.append(f"  {row['name']:24s} {row['value']:12.6g} {prior:>22s} {z:>6s}   {ci:27s} {row['unit']}{mark}")
    pairs = not_separable(result)
    if pairs:
        lines.append(f"  not separable by the data (|posterior correlation| > {NOT_SEPARABLE}): the prior decides")
        lines += [f"    {a} ~ {b}  rho = {r:+.3f}" for a, b, r in pairs]
    return lines
