"""The seed's Lagrangian model (appendix A/B, eqs. 6-9, with P2 = m2 c2^2 + I2).

State x = (dtheta1, dtheta2, theta1, theta2, T), input u (normalized command), output
y = (theta1, theta2). Parameters are :class:`~twin.parameters.IdentifiableParameters`, read from the
same MJCF as the MuJoCo twin, so the cross-check compares like with like.
"""

from __future__ import annotations

import math

import numpy as np

from twin.model import EQUILIBRIA
from twin.parameters import IdentifiableParameters

C_OUT = np.array([[0.0, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0, 0.0]])


def mass_matrix(p: IdentifiableParameters, theta2: float) -> np.ndarray:
    """M(theta), shape (2, 2), kg m^2."""
    c = np.cos(theta2)
    return np.array([[p.P1 + p.P2 + 2 * p.P3 * c, p.P2 + p.P3 * c], [p.P2 + p.P3 * c, p.P2]])


def f(x: np.ndarray, u: float, p: IdentifiableParameters) -> np.ndarray:
    """dx/dt for state x (5,) and command u; returns shape (5,).

    M(theta) q'' = (T, 0) - C(theta, q') q' - G(theta), solved in closed form (Cramer's rule on the
    symmetric positive definite 2x2 M; its condition number is ~50, so this is as accurate as an LU
    solve and several times faster, which matters inside the DOP853 reference solutions).
    """
    w1, w2, q1, q2, torque = (float(v) for v in x)
    s2, c2 = math.sin(q2), math.cos(q2)
    m11 = p.P1 + p.P2 + 2 * p.P3 * c2
    m12 = p.P2 + p.P3 * c2
    m22 = p.P2
    g12 = p.g2 * math.sin(q1 + q2)
    r1 = torque - (p.b1 - p.P3 * w2 * s2) * w1 + p.P3 * (w1 + w2) * s2 * w2 + p.g1 * math.sin(q1) + g12
    r2 = -p.P3 * w1 * s2 * w1 - p.b2 * w2 + g12
    det = m11 * m22 - m12 * m12
    return np.array([(m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det, w1, w2, (p.km * u - torque) / p.tau_e])


def equilibrium_state(name: str) -> np.ndarray:
    """x at a named equilibrium (up_up, up_down, down_up, down_down), shape (5,)."""
    theta1, theta2 = EQUILIBRIA[name]
    return np.array([0.0, 0.0, theta1, theta2, 0.0])


def linearize(
    p: IdentifiableParameters, x0: np.ndarray, u0: float = 0.0, *, eps: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time A (5, 5), B (5, 1) of f at (x0, u0), by central differences.

    f is smooth and its terms are O(1) in the state, so central differences at 1e-6 carry a
    relative truncation error of ~1e-12 and round-off of ~1e-10.
    """
    x0 = np.asarray(x0, dtype=float)
    A = np.empty((5, 5))
    for i in range(5):
        dx = np.zeros(5)
        dx[i] = eps
        A[:, i] = (f(x0 + dx, u0, p) - f(x0 - dx, u0, p)) / (2 * eps)
    B = ((f(x0, u0 + eps, p) - f(x0, u0 - eps, p)) / (2 * eps)).reshape(5, 1)
    return A, B


def controllability_rank(A: np.ndarray, B: np.ndarray) -> int:
    n = A.shape[0]
    blocks = [B]
    for _ in range(n - 1):
        blocks.append(A @ blocks[-1])
    return int(np.linalg.matrix_rank(np.hstack(blocks)))


def observability_rank(A: np.ndarray, C: np.ndarray = C_OUT) -> int:
    return controllability_rank(A.T, C.T)


def simulate(
    p: IdentifiableParameters,
    x0: np.ndarray,
    t: np.ndarray,
    u: np.ndarray,
    *,
    rtol: float = 1e-11,
    atol: float = 1e-12,
) -> np.ndarray:
    """Integrate f with a zero-order-held input and return x at times t, shape (len(t), 5).

    ``u[k]`` holds on [t[k], t[k+1]); each stretch of constant input is integrated separately
    (DOP853) so the input discontinuities do not spoil the tolerance, and samples inside a stretch
    come from the same integration (``t_eval``), which makes free motion one solve.
    """
    from scipy.integrate import solve_ivp

    t = np.asarray(t, dtype=float)
    u = np.asarray(u, dtype=float)
    out = np.empty((len(t), 5))
    x = np.asarray(x0, dtype=float)
    out[0] = x
    k = 0
    while k < len(t) - 1:
        end = k + 1
        while end < len(t) - 1 and u[end] == u[k]:
            end += 1
        sol = solve_ivp(
            lambda _t, s, uk=u[k]: f(s, uk, p),
            (t[k], t[end]),
            x,
            method="DOP853",
            rtol=rtol,
            atol=atol,
            t_eval=t[k + 1 : end + 1],
        )
        out[k + 1 : end + 1] = sol.y.T
        x = sol.y[:, -1]
        k = end
    return out
