"""Initial-state fits run by run: one Levenberg-Marquardt per run, all runs simulated together.

With the model's parameters held, each run's residuals depend on its own initial state only (its
free joints' angles and velocities, and where a backlash's link sits in its gap), so the least
squares problem is a set of small independent ones. One solver on all of them (one damping, one
step for every run, one stopping test on the summed cost) lets the runs it has already fitted
hold back the ones it has not: on the demo's round-2 windows, from the states fitted on the
readings, 13 of 27 windows were at their minimum from the start while others still lowered their
chi2 by thousands of noise variances after five joint iterations. Here every run has its own
damping, accepts or rejects its own steps and stops by its own tests
(identification.levenberg_marquardt.lm_steps, the same solver and tolerances); a round simulates
in one batch (one ``mujoco.rollout`` call per model structure, identification.objective.Simulator)
the trial or the Jacobian each unfinished run asks for, so a run that has stopped costs nothing.
Each run's result depends on its own data and start only, not on the other runs fitted with it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import mujoco
import numpy as np

from identification.levenberg_marquardt import Jacobian, Steps, Trial, lm_steps
from identification.objective import Objective, Row, fd_steps, sparse_broyden

Request = Trial | Jacobian


def per_run_fit(problem: Objective, *, max_iter: int, ftol: float, xtol: float, jacobian_every: int,
                on_iteration: Callable[[int, float], None] | None = None) -> tuple[np.ndarray, str, bool]:  # fmt: skip
    """The end point x (problem.nvar,) of every run's own fit of its initial-state variables from
    ``problem.x0`` (module doc; ``problem`` has no parameters), and a summary of how the runs
    stopped; ``problem.last`` holds that point. ``jacobian_every`` > 1 carries each run's Jacobian
    over its steps by Broyden's rule as the joint fit does (identification.fitting.fit).
    ``on_iteration(k, cost)``: once every run still iterating has taken k steps (at most
    ``max_iter`` calls, as a joint fit's), the summed cost of the best points the runs evaluated.
    Ctrl-C stops it with every run at the best point it evaluated (the third value
    True)."""
    if problem.npar:
        raise ValueError("per_run_fit: the problem has parameters shared by its runs")
    models = problem.models_at(problem.x0[:0])
    x = np.clip(problem.x0, problem.lower, problem.upper)
    cols = {i: np.array(ks) for i, ks in enumerate(problem.run_variables) if ks}
    best: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}  # run -> (cost, its x, prediction)
    taken = dict.fromkeys(cols, 0)  # run -> steps its solver has taken
    solvers = {i: _solver(problem, c, x, max_iter=max_iter, ftol=ftol, xtol=xtol, jacobian_every=jacobian_every,
                          on_iteration=lambda k, _cost, i=i: taken.__setitem__(i, k))
               for i, c in cols.items()}  # fmt: skip
    requests: dict[int, Request] = {i: next(s) for i, s in solvers.items()}
    stopped: dict[str, int] = {}
    reported = 0
    try:
        while requests:
            answers = _answers(problem, models, x, cols, requests, best)
            for i, answer in answers.items():
                try:
                    requests[i] = solvers[i].send(answer)
                except StopIteration as stop:
                    x[cols[i]], _, message = stop.value
                    stopped[message] = stopped.get(message, 0) + 1
                    del requests[i]
            slowest = min((taken[i] for i in requests), default=reported)
            if on_iteration is not None and slowest > reported:
                reported = slowest
                on_iteration(reported, sum(c for c, _, _ in best.values()))
    except KeyboardInterrupt:
        for i, (_, xi, _) in best.items():
            x[cols[i]] = xi
        _settle(problem, models, x, cols, best)
        return x, "interrupted: best point so far", True
    _settle(problem, models, x, cols, best)
    how = ", ".join(f"{n} {m}" for m, n in sorted(stopped.items()))
    return x, f"per run: {how}" if how else "no iterations", False


def _solver(problem: Objective, c: np.ndarray, x: np.ndarray, *, max_iter: int, ftol: float, xtol: float,
            jacobian_every: int, on_iteration: Callable[[int, float], None]) -> Steps:  # fmt: skip
    """One run's solver on its variables ``c`` (indices into x)."""
    every = np.arange(len(c))
    update = (lambda J, dz, r_old, r_new: sparse_broyden(J, dz, r_new - r_old, [(slice(None), every)])) \
        if jacobian_every > 1 else None  # fmt: skip
    return lm_steps(x[c].copy(), problem.lower[c], problem.upper[c], problem.scale[c], max_iter=max_iter,
                    ftol=ftol, xtol=xtol, update=update, jacobian_every=jacobian_every,
                    on_iteration=on_iteration)  # fmt: skip


def _at(x: np.ndarray, c: np.ndarray, xi: np.ndarray) -> np.ndarray:
    out = x.copy()
    out[c] = xi
    return out


def _answers(problem: Objective, models: list[mujoco.MjModel], x: np.ndarray, cols: Mapping[int, np.ndarray],
             requests: Mapping[int, Request], best: dict) -> dict[int, np.ndarray]:  # fmt: skip
    """Every request answered from one batch of simulations: a trial's residuals, a Jacobian's
    forward differences (steps flipped at the upper bound, as identification.objective.Objective.jac)."""
    rows: list[Row] = []
    tags: list[tuple[int, int, float]] = []  # (run, variable of the run or -1 for a trial, step)
    for i, req in requests.items():
        c = cols[i]
        if isinstance(req, Trial):
            rows.append(Row(i, models[i], tuple(problem.initial_of(i, _at(x, c, req.x)))))
            tags.append((i, -1, 0.0))
            continue
        steps = fd_steps(req.x, problem.scale[c], problem.upper[c])
        for k in range(len(c)):
            xk = req.x.copy()
            xk[k] += steps[k]
            rows.append(Row(i, models[i], tuple(problem.initial_of(i, _at(x, c, xk)))))
            tags.append((i, k, float(steps[k])))
    preds = problem.sim.run(rows)
    out: dict[int, np.ndarray] = {}
    for (i, k, step), y in zip(tags, preds, strict=True):
        req = requests[i]
        if k < 0:
            r = problem.run_residual(i, y)
            cost = 0.5 * float(r @ r)
            if i not in best or cost < best[i][0]:
                best[i] = (cost, req.x.copy(), y)
            out[i] = r
            problem.nfev += 1
            continue
        if i not in out:
            out[i] = np.zeros((len(req.r), len(cols[i])))
        col = (problem.residual_of(i, y) - req.r) / step
        out[i][:, k] = np.where(np.isfinite(col), col, 0.0)
    problem.njev += any(isinstance(req, Jacobian) for req in requests.values())
    return out


def _settle(problem: Objective, models: list[mujoco.MjModel], x: np.ndarray, cols: Mapping[int, np.ndarray],
            best: Mapping[int, tuple[float, np.ndarray, np.ndarray]]) -> None:  # fmt: skip
    """Keep ``x`` as ``problem``'s last point: each run's prediction there, simulated again only
    for a run whose end point is not the best it evaluated."""
    preds: list[np.ndarray | None] = [None] * len(problem.experiments)
    for i in range(len(problem.experiments)):
        if i in best and np.array_equal(best[i][1], x[cols[i]]):
            preds[i] = best[i][2]
    missing = [i for i, p in enumerate(preds) if p is None]
    init = problem.initial_at(x)
    problem.nfev += bool(missing)
    for i, y in zip(missing, problem.sim.run([Row(i, models[i], tuple(init[i])) for i in missing]), strict=True):
        preds[i] = y
    problem.kept(x, preds, models, init)  # type: ignore[arg-type]
