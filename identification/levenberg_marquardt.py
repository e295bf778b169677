"""Bounded Levenberg-Marquardt as a sequence of requests, so one solver drives one problem or many.

:func:`lm_steps` is the solver written as a generator: it yields a :class:`Trial` (the residuals
wanted at a point) or a :class:`Jacobian` (the Jacobian wanted at the current point) and is sent
the answer. :func:`levenberg_marquardt` answers each request at once with two callables, for one
problem whose variables are coupled (identification.fitting.fit); identification.per_run answers
the requests of many small independent problems together, one batched simulation per round.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator
from dataclasses import dataclass

import numpy as np

LAMBDA0 = 1e-8  # initial Marquardt damping, relative to diag(J^T J): start at Gauss-Newton
MAX_REJECTS = 12  # rejected trial steps in a row before giving up
MAX_REJECTS_UPDATED = 2  # ... on a Broyden-updated Jacobian, before computing the true one
RHO_MIN = 1e-4  # a trial is accepted when it achieves more than this share of its predicted decrease


@dataclass(frozen=True)
class Trial:
    """Wanted: the residuals at ``x``, or None once their cost (half the sum of squares) is sure to
    exceed ``bound`` (the solver rejects such a trial, so it need not be simulated to the end)."""

    x: np.ndarray
    bound: float


@dataclass(frozen=True)
class Jacobian:
    """Wanted: the Jacobian (n_residuals, n_variables) at ``x``, whose residuals are ``r``."""

    x: np.ndarray
    r: np.ndarray


Update = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
Steps = Generator["Trial | Jacobian", "np.ndarray | None", "tuple[np.ndarray, np.ndarray | None, str]"]


def levenberg_marquardt(
    x: np.ndarray,
    fun: Callable[[np.ndarray, float], np.ndarray | None],
    jac: Callable[[np.ndarray], np.ndarray],
    lower: np.ndarray,
    upper: np.ndarray,
    scale: np.ndarray,
    **options,
) -> tuple[np.ndarray, np.ndarray | None, str]:
    """:func:`lm_steps` (``options``: its keyword options) with its requests answered by
    ``fun(x, bound)`` and ``jac(x)``."""
    steps = lm_steps(x, lower, upper, scale, **options)
    request = next(steps)
    while True:
        answer = fun(request.x, request.bound) if isinstance(request, Trial) else jac(request.x)
        try:
            request = steps.send(answer)
        except StopIteration as stop:
            return stop.value


def lm_steps(
    x: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    scale: np.ndarray,
    *,
    max_iter: int,
    ftol: float,
    xtol: float,
    update: Update | None = None,
    jacobian_every: int = 1,
    on_iteration: Callable[[int, float], None] | None = None,
) -> Steps:
    """Bounded Levenberg-Marquardt on z = x / scale from ``x``; returns (x, J at x if converged
    else None, message) when it stops.

    Normal equations (J^T J + lambda D) dz = -J^T r with D = diag(J^T J) (Marquardt), solved on
    the (p, p) system: forming J^T J costs one BLAS product per iteration where an SVD of the
    tall J would cost several times more. A trial point is projected onto the bounds and accepted
    when it lowers the cost; lambda follows Nielsen's rule. A trial whose model diverges gets the
    penalty residual and is rejected. A trial whose predicted change is no decrease is not
    requested at all.

    With ``update`` (J_scaled, dz, r_old, r_new) -> J_scaled, the Jacobian is requested on every
    ``jacobian_every``-th iteration only and ``update`` carries J over the accepted steps in
    between; an iteration on an updated J that finds no acceptable step in two trials, or meets
    the gradient test, requests the true J first (and goes on from the damping it began with), and
    one whose step meets the ftol or xtol test makes the next iteration request it: only steps on
    a true J stop the fit. The returned J is always a requested one. ``on_iteration(k, cost)`` is
    called after the k-th iteration that took a step.
    """
    r = yield Trial(x, math.inf)
    if r is None:
        raise RuntimeError("fit: the start point was not evaluated")
    cost = 0.5 * float(r @ r)
    lam, nu = LAMBDA0, 2.0
    if max_iter < 1 or x.size == 0:
        return x, None, "no iterations"
    J: np.ndarray | None = None
    exact = False  # J is a requested one at x (not an update)
    since = 0  # updated iterations since the last request
    for iteration in range(1, max_iter + 1):
        if J is None:
            J, exact, since = (yield Jacobian(x, r)) * scale, True, 0
        lam0 = lam
        while True:
            A = J.T @ J
            g = J.T @ r
            d = np.diag(A).copy()
            d = np.maximum(d, 1e-12 * max(float(d.max()), 1e-300))
            converged = float(np.max(np.abs(g) / np.sqrt(d))) <= 1e-12 * math.sqrt(max(2 * cost, 1e-300))
            step = None
            if not converged:
                tries = MAX_REJECTS if exact else MAX_REJECTS_UPDATED
                step, lam, nu = yield from _damped_trials(x, cost, A, g, d, lam, nu, tries, lower, upper, scale)
            if step is not None or exact:
                break
            # the updated J failed: the true one decides, from the damping the iteration began with
            J, exact, since = (yield Jacobian(x, r)) * scale, True, 0
            lam, nu = lam0, 2.0
        if converged:
            return x, J / scale, "converged: gradient"
        if step is None:
            return x, J / scale, "converged: no step lowers the cost"
        x_new, dz, r_new, cost_new = step
        if on_iteration is not None:
            on_iteration(iteration, cost_new)
        small_f = cost - cost_new <= ftol * cost_new
        small_x = float(np.linalg.norm(dz)) <= xtol * (float(np.linalg.norm(x / scale)) + xtol)
        if (small_f or small_x) and exact:
            return x_new, J / scale, "converged: " + ("cost change below ftol" if small_f else "step below xtol")
        if update is not None and since + 1 < jacobian_every and not (small_f or small_x):
            J, exact, since = update(J, dz, r, r_new), False, since + 1  # type: ignore[arg-type]
        else:
            J = None  # a small step on an updated J is no sign of convergence: the true J decides
        x, r, cost = x_new, r_new, cost_new
    return x, None, "maximum number of iterations reached"


def _damped_trials(x: np.ndarray, cost: float, A: np.ndarray, g: np.ndarray, d: np.ndarray, lam: float, nu: float,
                   tries: int, lower: np.ndarray, upper: np.ndarray, scale: np.ndarray):  # fmt: skip
    """Up to ``tries`` damped steps (A + lam diag(d)) dz = -g from ``x`` (scaled variables), each
    projected onto the bounds and tried; the damping grows by Nielsen's rule after each rejection.
    Returns ((x_new, dz, r_new, cost_new) of the first accepted trial or None, lam, nu)."""
    for _reject in range(tries):
        try:
            dz = np.linalg.solve(A + lam * np.diag(d), -g)
        except np.linalg.LinAlgError:
            lam *= nu
            nu *= 2
            continue
        x_new = np.clip(x + dz * scale, lower, upper)
        dz = (x_new - x) / scale
        predicted = -float(g @ dz + 0.5 * dz @ A @ dz)
        # accepted iff rho > RHO_MIN: a trial found to cost more than this bound is rejected
        bound = (cost - RHO_MIN * predicted) * (1.0 + 1e-9)
        r_new = (yield Trial(x_new, bound)) if predicted > 0 else None
        cost_new = 0.5 * float(r_new @ r_new) if r_new is not None else math.inf
        rho = (cost - cost_new) / predicted if predicted > 0 else -1.0
        if rho > RHO_MIN and cost_new < cost:
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            return (x_new, dz, r_new, cost_new), lam, 2.0
        lam *= nu
        nu *= 2.0
    return None, lam, nu
