"""Controllers for the 5 ms loop: LQR + Luenberger observer (up-up), weighted PID and cascaded PID (down-down).

Every controller is designed on the linearization of the analytic model whose parameters are read
from the MJCF (:func:`twin.parameters.read_identifiable`), and implements the plug-in protocol of
:class:`Controller`: ``reset()``, ``step(t, y) -> u``, ``internals() -> dict`` and ``settings()``
(JSON-able, enough for :func:`make_controller` to rebuild it, e.g. in ``rotpend replay``).

Sign conventions (the twin's, NOTES): u > 0 is a positive motor torque, which turns theta1 positive;
angles in rad, theta = 0 up, theta2 relative to link 1.

PID (seed eq. 4-5): the weighted error is e = theta1 + pi + omega theta2 (rad; zero at down-down),
and the command is ``u = P e + I int(e) dt - D de/dt`` with the seed's (P, I, D) = (1, 0, -0.4),
omega = 2; de/dt is filtered, N s / (s + N), discretized by backward Euler. Why this sign
(closed-loop poles of the linearized twin, :func:`closed_loop_poles`): in continuous time only
``u = P e - D de/dt`` (P and -D both positive) is stable; ``u = P e + D de/dt`` has a real pole at
+156 rad/s and the negated laws ``u = -(P e +- D de/dt)`` (e = r - y) one at +1.9 rad/s. The sign of
P looks like positive feedback but is not: link 2 hangs, so after a slow move of link 1 theta2 ~
-delta theta1 and e ~ -delta theta1. Sampled at 5 ms the seed's D = -0.4 is stable only with a slow
derivative filter: |z|max = 1.127 (a growing 34 Hz oscillation) with N = 100 rad/s (Simulink's
default), stable for N <= 35 rad/s. The default N = 10 rad/s keeps the corner above the 6.5 rad/s
closed-loop swing mode (so D still acts as a derivative there) with a margin to that limit; the
swing is then damped with zeta = 0.067 (uncontrolled: 0.004).

Cascaded PID: the outer loop turns link 2's swing into a set point for link 1,
``theta1_ref = -pi + Kp2 theta2 + Kd2 dtheta2/dt``, and the inner loop tracks it,
``u = Kp1 (theta1_ref - theta1) - Kd1 dtheta1/dt`` (filtered derivatives as above). Gains not given
are designed on the MJCF's linearization (:func:`design_cascade`): a grid over the inner Kp1 and the
outer Kp2, Kd2 maximizing the smallest damping ratio of the discrete closed loop's modes.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import mujoco
import numpy as np

from twin.analytic import C_OUT, equilibrium_state, linearize
from twin.errors import ControllerError, ParameterError, show
from twin.model import EQUILIBRIA, load_spec
from twin.parameters import IdentifiableParameters, read_identifiable
from twin.signals import SAMPLE_PERIOD

SEED_Q = (10.0, 20.0, 200.0, 110.0, 10.0)
SEED_R = 350.0
SEED_OBSERVER_SPEED = 1.0 / 8.0  # the seed's `place(A', C', eig(A-B*K)/8)`: 8x slower (NOTES erratum 2)
DERIVATIVE_FILTER = 10.0  # rad/s, see the module docstring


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
            raise ControllerError("LQR design: non-finite gains")


def design_lqr(
    params: IdentifiableParameters,
    *,
    equilibrium: str = "up_up",
    Q: tuple[float, ...] = SEED_Q,
    R: float = SEED_R,
    h: float = SAMPLE_PERIOD,
    observer_speed: float = 3.0,
) -> LQRDesign:
    """LQR (``control.dlqr`` on ``control.c2d``) and observer (YT pole placement) at ``equilibrium``.

    The observer poles are the controller's continuous-time equivalents scaled by
    ``observer_speed``: z_obs = exp(observer_speed * log(z_ctrl)). 3 (default) is faster than the
    controller; :data:`SEED_OBSERVER_SPEED` = 1/8 is what the seed's code did.
    """
    if len(Q) != 5 or min(Q) < 0:
        raise ParameterError(f"LQR Q = {list(Q)}: need five non-negative weights")
    if not R > 0:
        raise ParameterError(f"LQR R = {show(R)}: must be > 0")
    if not observer_speed > 0:
        raise ParameterError(f"observer_speed = {show(observer_speed)}: must be > 0")
    x_eq = equilibrium_state(equilibrium)
    A, B = linearize(params, x_eq)
    Ad, Bd, C = _zoh(A, B, h)
    import control as ct

    K, _S, E = ct.dlqr(Ad, Bd, np.diag(Q), np.array([[R]]))
    poles = np.exp(observer_speed * np.log(E.astype(complex)))
    L = _place_observer(Ad, C, poles)
    return LQRDesign(
        Ad=Ad, Bd=Bd, C=C, K=np.asarray(K), L=L, E=np.asarray(E), observer_poles=poles, x_eq=x_eq, h=h
    )


def _zoh(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Ad, Bd, C) of the continuous (A, B, C_OUT) under a zero-order hold at period h (``control.c2d``).

    python-control and scipy.signal load here, when a design runs, not when a command's options are
    parsed (together they take over a second to import).
    """
    import control as ct

    sysd = ct.c2d(ct.ss(A, B, C_OUT, np.zeros((2, 1))), h, method="zoh")
    return np.asarray(sysd.A), np.asarray(sysd.B), np.asarray(sysd.C)


_POLE_TOLERANCE = 1e-6  # on z, |z| <= 1: an observer time constant off by < 1e-6 h


def _place_observer(Ad: np.ndarray, C: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """L (5, 2) with eig(Ad - L C Ad) = poles, by scipy's YT placement (what ``control.place`` calls).

    YT's robustness iteration need not converge: the fast motor mode gives a complex pair that the
    observer puts near z = 0, and for a fitted model the two nearly coincide (|z| ~ 1e-5,
    eigenvector condition ~1e7), so the iteration swaps between equivalent bases. The placement is
    exact regardless (error ~cond * eps ~ 1e-9), so the iteration runs its fixed count (``rtol=-1``,
    scipy's way to ask for no convergence test) and the achieved poles are checked here instead.
    """
    from scipy.signal import place_poles

    result = place_poles(Ad.T, (C @ Ad).T, poles, method="YT", rtol=-1, maxiter=30)
    L = np.asarray(result.gain_matrix).T
    achieved = np.sort_complex(np.linalg.eigvals(Ad - L @ C @ Ad))
    error = float(np.max(np.abs(achieved - np.sort_complex(poles))))
    if not error < _POLE_TOLERANCE:
        raise ControllerError(f"observer placement missed its poles by {error:.2e} (tolerance {_POLE_TOLERANCE:g})")
    return L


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


# -- closed-loop analysis of the PID structures ----------------------------------------------


def closed_loop_poles(
    params: IdentifiableParameters, *, kp: tuple[float, float], kd: tuple[float, float],
    N: float = DERIVATIVE_FILTER, h: float = SAMPLE_PERIOD, equilibrium: str = "down_down",
) -> np.ndarray:
    """Discrete closed-loop eigenvalues (9,) of ``u = kp . dy + kd . D[dy]`` on the ZOH twin at period h.

    dy = (theta1, theta2) - equilibrium (rad); D[.] is the backward-Euler filtered derivative of
    :class:`_FilteredDerivative`. The weighted PID (I = 0) is kp = (P, P omega), kd = (-D, -D omega);
    the cascade is kp = (-Kp1, Kp1 Kp2), kd = (-Kd1, Kp1 Kd2).
    """
    A, B = linearize(params, equilibrium_state(equilibrium))
    Ad, Bd, C = _zoh(A, B, h)
    return _closed_loop_eigs(Ad, Bd, C, np.asarray(kp, dtype=float), np.asarray(kd, dtype=float), N, h)


def _closed_loop_eigs(Ad: np.ndarray, Bd: np.ndarray, C: np.ndarray, kp: np.ndarray, kd: np.ndarray,
                      N: float, h: float) -> np.ndarray:
    a, b = 1.0 / (1.0 + N * h), N / (1.0 + N * h)
    # filter state per output i: (previous derivative v, previous sample s); v_k = a v - b s + b y_k
    Cv = np.zeros((2, 4))
    Dv = np.diag([b, b])
    Ac = np.zeros((4, 4))
    Bc = np.zeros((4, 2))
    for i in range(2):
        Cv[i, 2 * i], Cv[i, 2 * i + 1] = a, -b
        Ac[2 * i] = Cv[i]
        Bc[2 * i] = Dv[i]
        Bc[2 * i + 1, i] = 1.0
    Dc = kp[None] + kd[None] @ Dv
    Cc = kd[None] @ Cv
    M = np.block([[Ad + Bd @ Dc @ C, Bd @ Cc], [Bc @ C, Ac]])
    return np.linalg.eigvals(M)


def _min_damping(z: np.ndarray, h: float) -> float:
    """Smallest damping ratio over the oscillatory modes of discrete poles z (1 if none)."""
    s = np.log(z[np.abs(z) > 1e-12].astype(complex)) / h
    s = s[np.abs(s.imag) > 1e-9]
    return float(np.min(-s.real / np.abs(s))) if len(s) else 1.0


@dataclass(frozen=True)
class CascadeDesign:
    """Cascade gains and what they give: ``poles`` (9,) discrete closed loop, ``zeta`` its smallest damping."""

    Kp1: float
    Kd1: float
    Kp2: float
    Kd2: float
    poles: np.ndarray
    zeta: float


def design_cascade(
    params: IdentifiableParameters, *, N: float = DERIVATIVE_FILTER, h: float = SAMPLE_PERIOD,
    inner_speed: float = 2.0, Kp2: tuple[float, ...] = tuple(np.linspace(0.0, 3.0, 25)),
    Kd2: tuple[float, ...] = tuple(np.linspace(-0.4, 0.1, 21)),
) -> CascadeDesign:
    """Two-step design of the cascade at down-down on the ZOH linearization at period h.

    Inner loop first: with link 1 heavily damped (b1), theta1 / u ~ km / (s (b1 + P1 s)), so
    ``u = Kp1 (theta1_ref - theta1)`` closes at ~km Kp1 / b1 rad/s; Kp1 puts that at
    ``inner_speed`` times the link-2 swing frequency (|Im| of the lightly damped pair), so the
    inner loop is faster than what the outer one regulates. Kd1 = 0: b1 already damps link 1.
    Outer loop then: the (Kp2, Kd2) on the grid whose closed loop is stable with the largest
    smallest damping ratio of its modes.
    """
    if not inner_speed > 0:
        raise ParameterError(f"cascade inner_speed = {show(inner_speed)}: must be > 0")
    A, B = linearize(params, equilibrium_state("down_down"))
    swing = float(np.max(np.abs(np.linalg.eigvals(A).imag)))
    Kp1 = inner_speed * swing * params.b1 / params.km
    Ad, Bd, C = _zoh(A, B, h)
    best: CascadeDesign | None = None
    for k2 in Kp2:
        for d2 in Kd2:
            z = _closed_loop_eigs(Ad, Bd, C, np.array([-Kp1, Kp1 * k2]), np.array([0.0, Kp1 * d2]), N, h)
            if np.max(np.abs(z)) >= 1.0:
                continue
            zeta = _min_damping(z, h)
            if best is None or zeta > best.zeta:
                best = CascadeDesign(float(Kp1), 0.0, float(k2), float(d2), z, zeta)
    if best is None:
        raise ControllerError("cascade design: no stable outer gains on the grid")
    return best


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
                raise ParameterError(f"PID {key} = {show(value)}: must be finite")
        if N <= 0 or h <= 0:
            raise ParameterError(f"PID N = {show(N)}, h = {show(h)}: must be > 0")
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
        self, *, Kp1: float = 2.9, Kd1: float = 0.0, Kp2: float = 0.25, Kd2: float = -0.05,
        N: float = DERIVATIVE_FILTER, h: float = SAMPLE_PERIOD,
    ) -> None:
        for key, value in (("Kp1", Kp1), ("Kd1", Kd1), ("Kp2", Kp2), ("Kd2", Kd2), ("N", N), ("h", h)):
            if not math.isfinite(value):
                raise ParameterError(f"cascade {key} = {show(value)}: must be finite")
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


@functools.lru_cache(maxsize=16)
def _cached_cascade(params: IdentifiableParameters, N: float, h: float) -> CascadeDesign:
    return design_cascade(params, N=N, h=h)


def controller_equilibrium(name: str) -> str:
    """The equilibrium a registered controller regulates (up_up, down_down, ...)."""
    if name not in CONTROLLERS:
        raise ControllerError(f"unknown controller {name!r}: expected one of {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name].equilibrium


def _numbers(name: str, settings: dict[str, object]) -> dict[str, float]:
    """The settings as floats; a value that is not a number raises ControllerError naming it."""
    out = {}
    for key, value in settings.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ControllerError(f"controller {name!r}: setting {key} = {show(value)}: must be a number")
        out[key] = float(value)
    return out


def _weights(value: object) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or any(isinstance(q, bool) or not isinstance(q, (int, float)) for q in value):
        raise ControllerError(f"controller 'lqr': setting Q = {show(value)}: must be a list of five numbers")
    return tuple(float(q) for q in value)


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
        return PIDController(**_numbers(name, settings))  # type: ignore[arg-type]
    if name == "cascade":
        gains = _numbers(name, settings)
        if not {"Kp1", "Kd1", "Kp2", "Kd2"} <= set(gains):
            spec = spec_or_model_path if isinstance(spec_or_model_path, mujoco.MjSpec) else load_spec(spec_or_model_path)
            design = _cached_cascade(read_identifiable(spec), gains.get("N", DERIVATIVE_FILTER),
                                     gains.get("h", SAMPLE_PERIOD))
            gains = {"Kp1": design.Kp1, "Kd1": design.Kd1, "Kp2": design.Kp2, "Kd2": design.Kd2} | gains
        return CascadeController(**gains)
    if name == "none":
        return ZeroController()
    spec = spec_or_model_path if isinstance(spec_or_model_path, mujoco.MjSpec) else load_spec(spec_or_model_path)
    params = read_identifiable(spec)
    equilibrium = str(settings.get("equilibrium", "up_up"))
    if equilibrium not in EQUILIBRIA:
        raise ControllerError(f"lqr equilibrium {equilibrium!r}: expected one of {', '.join(EQUILIBRIA)}")
    Q = _weights(settings.get("Q", SEED_Q))
    numbers = _numbers(name, {k: v for k, v in settings.items() if k in ("R", "observer_speed", "h")})
    R, observer_speed = numbers.get("R", SEED_R), numbers.get("observer_speed", 3.0)
    h = numbers.get("h", SAMPLE_PERIOD)
    try:
        design = design_lqr(params, equilibrium=equilibrium, Q=Q, R=R, h=h, observer_speed=observer_speed)
    except (ValueError, np.linalg.LinAlgError) as err:
        raise ControllerError(f"lqr design failed: {err}") from None
    full = {"Q": list(Q), "R": R, "observer_speed": observer_speed, "equilibrium": equilibrium, "h": h}
    return LQRController(design, settings=full)
