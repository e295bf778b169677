"""Controllers for the 5 ms loop: LQR + Luenberger observer (up-up), weighted PID and cascaded PID (down-down).

Every controller is designed on the linearization of the analytic model whose parameters are read
from the MJCF (:func:`twin.parameters.read_identifiable`), and implements the plug-in protocol of
:class:`Controller`: ``reset()``, ``step(t, y) -> u``, ``internals() -> dict`` and ``settings()``
(JSON-able, enough for :func:`make_controller` to rebuild it, e.g. in ``rotpend replay``).

Sign conventions (the twin's, NOTES): u > 0 is a positive motor torque, which turns theta1 positive;
angles in rad, theta = 0 up, theta2 relative to link 1.

PID (seed eq. 4-5): the weighted error is e = theta1 + pi + omega theta2 (rad; zero at down-down),
and the command is ``u = P e + I int(e) dt - D de/dt`` with the seed's (P, I, D) = (1, 0, -0.4),
omega = 2; de/dt is filtered, D s / (1 + s / N) with N = 100 rad/s (Simulink's default filter).
The seed's D enters with a minus sign: on the twin, P and -D of the same sign is the only
stabilizing choice. The literal ``u = P e + D de/dt`` with D = -0.4 has a real closed-loop pole at
+156 rad/s, and negating the whole law (e = r - y) leaves one at +1.9 rad/s.

Cascaded PID: the outer loop turns link 2's swing into a set point for link 1,
``theta1_ref = -pi + Kp2 theta2 + Kd2 dtheta2/dt``, and the inner loop tracks it,
``u = Kp1 (theta1_ref - theta1) - Kd1 dtheta1/dt`` (filtered derivatives as above).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import control as ct
import mujoco
import numpy as np

from twin.analytic import C_OUT, equilibrium_state, linearize
from twin.errors import ControllerError
from twin.model import EQUILIBRIA, load_spec
from twin.parameters import IdentifiableParameters, read_identifiable
from twin.signals import SAMPLE_PERIOD

SEED_Q = (10.0, 20.0, 200.0, 110.0, 10.0)
SEED_R = 350.0
SEED_OBSERVER_SPEED = 1.0 / 8.0  # the seed's `place(A', C', eig(A-B*K)/8)`: 8x slower (NOTES erratum 2)
DERIVATIVE_FILTER = 100.0  # rad/s


@runtime_checkable
class Controller(Protocol):
    """What the loop needs from a controller; ``y`` is (theta1, theta2) in rad after the sensor chain."""

    name: str

    def reset(self) -> None: ...

    def step(self, t: float, y: np.ndarray) -> float: ...

    def internals(self) -> dict[str, float]: ...

    def settings(self) -> dict[str, object]: ...


# -- LQR + observer ------------------------------------------------------------------------------


@dataclass(frozen=True)
class LQRDesign:
    """Discrete LQR + current-estimator observer at an equilibrium, period h (s).

    ``Ad`` (5, 5), ``Bd`` (5, 1), ``C`` (2, 5) the ZOH model in deviation coordinates; ``K`` (1, 5)
    with u = -K (x - x_eq); ``L`` (5, 2) with the correction x <- x + L (y - C x) after each
    prediction, so the estimation error evolves with Ad - L C Ad. ``E`` / ``observer_poles``: the
    discrete closed-loop and observer eigenvalues.
    """

    Ad: np.ndarray
    Bd: np.ndarray
    C: np.ndarray
    K: np.ndarray
    L: np.ndarray
    E: np.ndarray
    observer_poles: np.ndarray
    x_eq: np.ndarray
    h: float

    def __post_init__(self) -> None:
        if self.K.shape != (1, 5) or self.L.shape != (5, 2) or self.Ad.shape != (5, 5):
            raise ValueError(f"LQR design shapes: K {self.K.shape}, L {self.L.shape}, Ad {self.Ad.shape}")
        if not (np.all(np.isfinite(self.K)) and np.all(np.isfinite(self.L))):
            raise ValueError("LQR design: non-finite gains")


def design_lqr(
    params: IdentifiableParameters,
    *,
    equilibrium: str = "up_up",
    Q: tuple[float, ...] = SEED_Q,
    R: float = SEED_R,
    h: float = SAMPLE_PERIOD,
    observer_speed: float = 3.0,
) -> LQRDesign:
    """LQR (``control.dlqr`` on ``control.c2d``) and observer (``control.place``) at ``equilibrium``.

    The observer poles are the controller's continuous-time equivalents scaled by
    ``observer_speed``: z_obs = exp(observer_speed * log(z_ctrl)). 3 (default) is faster than the
    controller; :data:`SEED_OBSERVER_SPEED` = 1/8 is what the seed's code did.
    """
    if len(Q) != 5 or min(Q) < 0:
        raise ValueError(f"LQR Q = {Q!r}: need five non-negative weights")
    if not R > 0:
        raise ValueError(f"LQR R = {R!r}: must be > 0")
    if not observer_speed > 0:
        raise ValueError(f"observer_speed = {observer_speed!r}: must be > 0")
    x_eq = equilibrium_state(equilibrium)
    A, B = linearize(params, x_eq)
    sysd = ct.c2d(ct.ss(A, B, C_OUT, np.zeros((2, 1))), h, method="zoh")
    Ad, Bd, C = np.asarray(sysd.A), np.asarray(sysd.B), np.asarray(sysd.C)
    K, _S, E = ct.dlqr(Ad, Bd, np.diag(Q), np.array([[R]]))
    poles = np.exp(observer_speed * np.log(E.astype(complex)))
    L = np.asarray(ct.place(Ad.T, (C @ Ad).T, poles)).T
    return LQRDesign(
        Ad=Ad, Bd=Bd, C=C, K=np.asarray(K), L=L, E=np.asarray(E), observer_poles=poles, x_eq=x_eq, h=h
    )


class LQRController:
    """u = -K x_hat with a Luenberger observer; the estimate starts at the first reading, at rest.

    One tick is x_hat <- M x_hat + N u + L (y - y_eq) with M = (I - L C) Ad and N = (I - L C) Bd
    (prediction and correction folded into one 5 x 8 product, done on floats: for these sizes
    plain arithmetic is cheaper than numpy's call overhead).
    """

    name = "lqr"

    def __init__(self, design: LQRDesign, *, settings: dict[str, object] | None = None) -> None:
        self.design = design
        self._settings = dict(settings or {})
        correction = np.eye(5) - design.L @ design.C
        G = np.hstack([correction @ design.Ad, correction @ design.Bd, design.L])
        self._rows = tuple(tuple(row) for row in G.tolist())
        self._K = tuple(float(k) for k in design.K[0])
        self._x_eq = tuple(float(v) for v in design.x_eq)
        self.reset()

    def reset(self) -> None:
        self._dx: tuple[float, ...] | None = None
        self._u = 0.0
        self._raw = math.nan

    @property
    def estimate(self) -> np.ndarray | None:
        """Current state estimate x_hat (5,) in absolute coordinates, or None before the first step."""
        if self._dx is None:
            return None
        e = self._x_eq
        a, b, c, d, f = self._dx
        return np.array((a + e[0], b + e[1], c + e[2], d + e[3], f + e[4]))

    def step(self, t: float, y: np.ndarray) -> float:
        x_eq = self._x_eq
        y1, y2 = y.tolist() if isinstance(y, np.ndarray) else (float(y[0]), float(y[1]))
        dy1, dy2 = y1 - x_eq[2], y2 - x_eq[3]
        if self._dx is None:
            dx: tuple[float, ...] = (0.0, 0.0, dy1, dy2, 0.0)
        else:
            a, b, c, d, e = self._dx
            u = self._u
            r0, r1, r2, r3, r4 = self._rows
            dx = (
                r0[0] * a + r0[1] * b + r0[2] * c + r0[3] * d + r0[4] * e + r0[5] * u + r0[6] * dy1 + r0[7] * dy2,
                r1[0] * a + r1[1] * b + r1[2] * c + r1[3] * d + r1[4] * e + r1[5] * u + r1[6] * dy1 + r1[7] * dy2,
                r2[0] * a + r2[1] * b + r2[2] * c + r2[3] * d + r2[4] * e + r2[5] * u + r2[6] * dy1 + r2[7] * dy2,
                r3[0] * a + r3[1] * b + r3[2] * c + r3[3] * d + r3[4] * e + r3[5] * u + r3[6] * dy1 + r3[7] * dy2,
                r4[0] * a + r4[1] * b + r4[2] * c + r4[3] * d + r4[4] * e + r4[5] * u + r4[6] * dy1 + r4[7] * dy2,
            )
        self._dx = dx
        k0, k1, k2, k3, k4 = self._K
        command = -(k0 * dx[0] + k1 * dx[1] + k2 * dx[2] + k3 * dx[3] + k4 * dx[4])
        self._raw = command
        self._u = 1.0 if command > 1.0 else (-1.0 if command < -1.0 else command)
        return self._u

    def internals(self) -> dict[str, float]:
        """``u_unsaturated``: -K x_hat before the |u| <= 1 clip (the estimate itself is logged apart)."""
        return {"u_unsaturated": self._raw}

    def settings(self) -> dict[str, object]:
        return dict(self._settings)


# -- PID --------------------------------------------------------------------------------------


class _FilteredDerivative:
    """de/dt through N / (1 + N/s), backward Euler at period h; first output 0."""

    def __init__(self, N: float, h: float) -> None:
        self.N, self.h = N, h
        self.reset()

    def reset(self) -> None:
        self.previous: float | None = None
        self.value = 0.0

    def update(self, e: float) -> float:
        if self.previous is not None:
            self.value = (self.value + self.N * (e - self.previous)) / (1.0 + self.N * self.h)
        self.previous = e
        return self.value


class PIDController:
    """Weighted-error PID at down-down: e = theta1 + pi + omega theta2, u = P e + I int e - D de/dt."""

    name = "pid"

    def __init__(
        self, *,
        P: float = 1.0,
        I: float = 0.0,  # noqa: E741 - the seed's name for the integral gain
        D: float = -0.4,
        omega: float = 2.0,
        N: float = DERIVATIVE_FILTER, h: float = SAMPLE_PERIOD,
    ) -> None:
        for key, value in (("P", P), ("I", I), ("D", D), ("omega", omega), ("N", N), ("h", h)):
            if not math.isfinite(value):
                raise ValueError(f"PID {key} = {value!r}: must be finite")
        if N <= 0 or h <= 0:
            raise ValueError(f"PID N = {N!r}, h = {h!r}: must be > 0")
        self.P, self.I, self.D, self.omega, self.N, self.h = P, I, D, omega, N, h
        self._deriv = _FilteredDerivative(N, h)
        self.reset()

    def reset(self) -> None:
        self._deriv.reset()
        self._integral = 0.0
        self._e = self._de = 0.0

    def step(self, t: float, y: np.ndarray) -> float:
        theta1, theta2 = float(y[0]), float(y[1])
        e = theta1 + math.pi + self.omega * theta2
        self._de = self._deriv.update(e)
        self._integral += e * self.h
        self._e = e
        u = self.P * e + self.I * self._integral - self.D * self._de
        return min(1.0, max(-1.0, u))

    def internals(self) -> dict[str, float]:
        return {"e": self._e, "de": self._de, "integral": self._integral}

    def settings(self) -> dict[str, object]:
        return {"P": self.P, "I": self.I, "D": self.D, "omega": self.omega, "N": self.N, "h": self.h}


class CascadeController:
    """Cascaded PID at down-down: outer loop theta2 -> theta1 set point, inner loop theta1 -> u."""

    name = "cascade"

    def __init__(
        self, *, Kp1: float = 0.5, Kd1: float = 0.0, Kp2: float = 0.5, Kd2: float = -0.1,
        N: float = DERIVATIVE_FILTER, h: float = SAMPLE_PERIOD,
    ) -> None:
        for key, value in (("Kp1", Kp1), ("Kd1", Kd1), ("Kp2", Kp2), ("Kd2", Kd2), ("N", N), ("h", h)):
            if not math.isfinite(value):
                raise ValueError(f"cascade {key} = {value!r}: must be finite")
        self.Kp1, self.Kd1, self.Kp2, self.Kd2, self.N, self.h = Kp1, Kd1, Kp2, Kd2, N, h
        self._d1 = _FilteredDerivative(N, h)
        self._d2 = _FilteredDerivative(N, h)
        self.reset()

    def reset(self) -> None:
        self._d1.reset()
        self._d2.reset()
        self._ref = -math.pi

    def step(self, t: float, y: np.ndarray) -> float:
        theta1, theta2 = float(y[0]), float(y[1])
        self._ref = -math.pi + self.Kp2 * theta2 + self.Kd2 * self._d2.update(theta2)
        u = self.Kp1 * (self._ref - theta1) - self.Kd1 * self._d1.update(theta1)
        return min(1.0, max(-1.0, u))

    def internals(self) -> dict[str, float]:
        return {"theta1_ref": self._ref, "dtheta1_filt": self._d1.value, "dtheta2_filt": self._d2.value}

    def settings(self) -> dict[str, object]:
        return {"Kp1": self.Kp1, "Kd1": self.Kd1, "Kp2": self.Kp2, "Kd2": self.Kd2, "N": self.N, "h": self.h}


class ZeroController:
    """u = 0 always: the uncontrolled reference runs (seed Table 5 normalization)."""

    name = "none"

    def reset(self) -> None:
        return None

    def step(self, t: float, y: np.ndarray) -> float:
        return 0.0

    def internals(self) -> dict[str, float]:
        return {}

    def settings(self) -> dict[str, object]:
        return {}


# -- registry ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Entry:
    help: str
    equilibrium: str
    options: tuple[str, ...] = field(default_factory=tuple)


CONTROLLERS: dict[str, _Entry] = {
    "lqr": _Entry("LQR + Luenberger observer at up-up (seed Q, R)", "up_up",
                  ("Q", "R", "observer_speed", "equilibrium", "h")),
    "pid": _Entry("weighted-error PID at down-down (seed P, I, D, omega)", "down_down",
                  ("P", "I", "D", "omega", "N", "h")),
    "cascade": _Entry("cascaded PID at down-down (outer theta2, inner theta1)", "down_down",
                      ("Kp1", "Kd1", "Kp2", "Kd2", "N", "h")),
    "none": _Entry("no control, u = 0 (reference runs)", "down_down", ()),
}


def controller_equilibrium(name: str) -> str:
    """The equilibrium a registered controller regulates (up_up, down_down, ...)."""
    if name not in CONTROLLERS:
        raise ControllerError(f"unknown controller {name!r}: expected one of {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name].equilibrium


def make_controller(
    name: str, spec_or_model_path: mujoco.MjSpec | str | Path | None = None, **settings: object
) -> Controller:
    """Build a registered controller (lqr, pid, cascade, none) designed on the given MJCF.

    ``settings`` override the defaults (``Q``, ``R``, ``observer_speed`` for lqr; ``P``, ``I``,
    ``D``, ``omega`` for pid; ``Kp1``... for cascade). Unknown names or options raise
    ControllerError with a one-line message.
    """
    controller_equilibrium(name)
    unknown = sorted(set(settings) - set(CONTROLLERS[name].options))
    if unknown:
        raise ControllerError(
            f"controller {name!r}: unknown setting(s) {', '.join(unknown)}; "
            f"allowed: {', '.join(CONTROLLERS[name].options) or 'none'}"
        )
    if name == "pid":
        return PIDController(**{k: float(v) for k, v in settings.items()})  # type: ignore[arg-type]
    if name == "cascade":
        return CascadeController(**{k: float(v) for k, v in settings.items()})  # type: ignore[arg-type]
    if name == "none":
        return ZeroController()
    spec = spec_or_model_path if isinstance(spec_or_model_path, mujoco.MjSpec) else load_spec(spec_or_model_path)
    params = read_identifiable(spec)
    equilibrium = str(settings.get("equilibrium", "up_up"))
    if equilibrium not in EQUILIBRIA:
        raise ControllerError(f"lqr equilibrium {equilibrium!r}: expected one of {', '.join(EQUILIBRIA)}")
    Q = tuple(float(q) for q in settings.get("Q", SEED_Q))  # type: ignore[union-attr]
    R = float(settings.get("R", SEED_R))  # type: ignore[arg-type]
    observer_speed = float(settings.get("observer_speed", 3.0))  # type: ignore[arg-type]
    h = float(settings.get("h", SAMPLE_PERIOD))  # type: ignore[arg-type]
    try:
        design = design_lqr(params, equilibrium=equilibrium, Q=Q, R=R, h=h, observer_speed=observer_speed)
    except (ValueError, np.linalg.LinAlgError) as err:
        raise ControllerError(f"lqr design failed: {err}") from None
    full = {"Q": list(Q), "R": R, "observer_speed": observer_speed, "equilibrium": equilibrium, "h": h}
    return LQRController(design, settings=full)
