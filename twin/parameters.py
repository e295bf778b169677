"""Typed views of the twin's physical parameters, read from and written to the MJCF by name.

The MJCF is the one source of truth. :class:`PhysicalParameters` is the seed's list (Table 4);
:class:`IdentifiableParameters` holds the nine combinations that the dynamics depend on
(P1, P2, P3, g1, g2, b1, b2, km, tau_e). ``l2`` is listed for completeness: it is the visual length
of link 2 and does not enter the dynamics. Within a link, (m, c, I) cannot be told apart from
angle data; only the combinations can. ``l1 = P3 g / g2`` is identifiable.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import mujoco
import numpy as np

from twin.errors import ModelError, ParameterError, show
from twin.files import atomic_write
from twin.model import ACTUATOR

_POSITIVE = ("m1", "I1", "m2", "I2", "km", "tau_e", "l1", "l2", "P1", "P2")
_NONNEGATIVE = ("b1", "b2")


def _check(obj: object) -> None:
    for f in fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ParameterError(f"parameter {f.name} = {show(value)}: must be a finite number")
        if f.name in _POSITIVE and value <= 0:
            raise ParameterError(f"parameter {f.name} = {show(value)}: must be > 0")
        if f.name in _NONNEGATIVE and value < 0:
            raise ParameterError(f"parameter {f.name} = {show(value)}: must be >= 0")


@dataclass(frozen=True)
class PhysicalParameters:
    """The seed's parameters (SI units: m, kg, kg m^2 about each link's COM, N m s/rad, N m, s).

    ``l2`` does not enter the dynamics. ``c1``, ``c2`` may be negative (COM below the hinge).
    """

    l1: float
    m1: float
    c1: float
    I1: float
    b1: float
    m2: float
    c2: float
    I2: float
    b2: float
    km: float
    tau_e: float
    l2: float = 0.1
    g: float = 9.81

    def __post_init__(self) -> None:
        _check(self)

    def identifiable(self) -> IdentifiableParameters:
        """The nine combinations that the equations of motion depend on."""
        return IdentifiableParameters(
            P1=self.m1 * self.c1**2 + self.m2 * self.l1**2 + self.I1,
            P2=self.m2 * self.c2**2 + self.I2,
            P3=self.m2 * self.l1 * self.c2,
            g1=(self.m1 * self.c1 + self.m2 * self.l1) * self.g,
            g2=self.m2 * self.c2 * self.g,
            b1=self.b1,
            b2=self.b2,
            km=self.km,
            tau_e=self.tau_e,
            g=self.g,
        )

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class IdentifiableParameters:
    """P1, P2 (kg m^2), P3 (kg m^2), g1, g2 (N m), b1, b2 (N m s/rad), km (N m), tau_e (s)."""

    P1: float
    P2: float
    P3: float
    g1: float
    g2: float
    b1: float
    b2: float
    km: float
    tau_e: float
    g: float = 9.81

    def __post_init__(self) -> None:
        _check(self)

    def as_dict(self) -> dict[str, float]:
        return {k: v for k, v in asdict(self).items() if k != "g"}

    def vector(self) -> np.ndarray:
        return np.array(list(self.as_dict().values()))

    def to_physical(self, prior: PhysicalParameters) -> PhysicalParameters:
        """Split the combinations into (l1, m, c, I), keeping the prior's masses and l2.

        l1 = P3 g / g2 is fixed by the data; each link's mass is not, so it is taken from the
        prior and c, I follow. Raises ParameterError if that split needs a negative inertia.
        """
        g = self.g
        m2c2 = self.g2 / g
        if m2c2 == 0:
            raise ParameterError("parameter g2 = 0: link 2 has no gravity moment, l1 is undefined")
        l1 = self.P3 / m2c2
        m2 = prior.m2
        c2 = m2c2 / m2
        I2 = self.P2 - m2 * c2**2
        m1 = prior.m1
        c1 = (self.g1 / g - m2 * l1) / m1
        I1 = self.P1 - m1 * c1**2 - m2 * l1**2
        for name, value in (("I1", I1), ("I2", I2)):
            if value <= 0:
                raise ParameterError(
                    f"parameter {name} = {value:.3g}: these combinations need a different mass split "
                    f"(m1={m1}, m2={m2} from the prior)"
                )
        return PhysicalParameters(
            l1=l1,
            m1=m1,
            c1=c1,
            I1=I1,
            b1=self.b1,
            m2=m2,
            c2=c2,
            I2=I2,
            b2=self.b2,
            km=self.km,
            tau_e=self.tau_e,
            l2=prior.l2,
            g=g,
        )


def _need(element: object, what: str) -> object:
    if element is None:
        raise ModelError(f"model has no {what}")
    return element


def _yaxis_inertia(body: mujoco.MjsBody) -> float:
    """Inertia about the hinge axis (y) of a body's explicit inertial (diag or full form)."""
    full = np.asarray(body.fullinertia, dtype=float)
    if np.isfinite(full[0]):
        return float(full[1])
    return float(body.inertia[1])


def read_parameters(spec: mujoco.MjSpec) -> PhysicalParameters:
    """Read the seed's parameters from an MJCF spec by element name (link1, link2, theta1, ...)."""
    link1 = _need(spec.body("link1"), "body 'link1'")
    link2 = _need(spec.body("link2"), "body 'link2'")
    j1 = _need(spec.joint("theta1"), "joint 'theta1'")
    j2 = _need(spec.joint("theta2"), "joint 'theta2'")
    motor = _need(spec.actuator(ACTUATOR), f"actuator {ACTUATOR!r}")
    geom2 = spec.geom("link2")
    l2 = 0.1
    if geom2 is not None and geom2.fromto is not None and np.all(np.isfinite(geom2.fromto)):
        ft = np.asarray(geom2.fromto)
        length = float(np.linalg.norm(ft[3:] - ft[:3]))
        if length > 0:
            l2 = length
    gravity = float(-spec.option.gravity[2])
    return PhysicalParameters(
        l1=float(link2.pos[2]),
        m1=float(link1.mass),
        c1=float(link1.ipos[2]),
        I1=_yaxis_inertia(link1),
        b1=float(j1.damping[0]),
        m2=float(link2.mass),
        c2=float(link2.ipos[2]),
        I2=_yaxis_inertia(link2),
        b2=float(j2.damping[0]),
        km=float(motor.gainprm[0]),
        tau_e=float(motor.dynprm[0]),
        l2=l2,
        g=gravity,
    )


def write_parameters(spec: mujoco.MjSpec, params: PhysicalParameters) -> mujoco.MjSpec:
    """Write ``params`` into ``spec`` in place (and return it). Validated on construction already.

    The hinge-axis inertia is set on all three principal axes, as in the shipped model; the
    higher damping coefficients (quadratic, cubic) of each joint are kept.
    """
    link1 = _need(spec.body("link1"), "body 'link1'")
    link2 = _need(spec.body("link2"), "body 'link2'")
    j1 = _need(spec.joint("theta1"), "joint 'theta1'")
    j2 = _need(spec.joint("theta2"), "joint 'theta2'")
    motor = _need(spec.actuator(ACTUATOR), f"actuator {ACTUATOR!r}")
    for body, m, c, inertia in (
        (link1, params.m1, params.c1, params.I1),
        (link2, params.m2, params.c2, params.I2),
    ):
        body.mass = m
        body.ipos = [0.0, 0.0, c]
        body.inertia = [inertia, inertia, inertia]
        body.fullinertia = [np.nan] * 6
        body.explicitinertial = True
    link2.pos = [0.0, 0.0, params.l1]
    geom1 = spec.geom("link1")
    if geom1 is not None:
        geom1.fromto = [0.0, 0.0, 0.0, 0.0, 0.0, params.l1]
        geom1.pos = [0.0, 0.0, 0.0]  # a file saved compiled has pos/quat instead: fromto replaces them
        geom1.quat = [1.0, 0.0, 0.0, 0.0]
    for joint, b in ((j1, params.b1), (j2, params.b2)):
        damping = list(joint.damping)
        damping[0] = b
        joint.damping = damping
    gain = list(motor.gainprm)
    gain[0] = params.km
    motor.gainprm = gain
    dyn = list(motor.dynprm)
    dyn[0] = params.tau_e
    motor.dynprm = dyn
    spec.option.gravity = [0.0, 0.0, -params.g]
    return spec


def read_identifiable(spec: mujoco.MjSpec) -> IdentifiableParameters:
    return read_parameters(spec).identifiable()


def to_xml(spec: mujoco.MjSpec) -> str:
    """MJCF text of ``spec`` with every number exactly as held (round-trips bit for bit).

    ``MjSpec.to_xml`` saves the compiled values by default, rounded to 6 significant digits, which
    would lose identified parameters; saving the spec as written (``savecompiled = False``) keeps
    them. The setting is restored afterwards and is not itself saved.
    """
    previous = spec.compiler.savecompiled
    spec.compiler.savecompiled = False
    try:
        return spec.to_xml()
    finally:
        spec.compiler.savecompiled = previous


def save_model(spec: mujoco.MjSpec, path: str | Path) -> Path:
    """Write ``spec`` as exact MJCF to ``path`` atomically; returns the path."""
    return atomic_write(path, to_xml(spec))
