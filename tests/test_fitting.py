"""Unit tests of identification/fitting.py on a small problem: link 2's damping from free swings.

The data are free swings of link 2 with link 1 held at -pi, simulated on the shipped twin with
theta2's damping b2 moved 30 % off nominal (identification.experiments.predict), plus white
Gaussian noise of SIGMA rad. Gaussian noise (no quantization) keeps the least-squares statistics
exact to first order, so the reported standard errors and 95 % intervals can be checked against
the truth.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from identification.experiments import Experiment, compile_for, predict
from identification.fitting import FitParameter, fit
from twin.errors import ParameterError
from twin.signals import time_grid

SIGMA = 0.002  # rad, noise of the synthetic readings (the lab's sensors: ~1.5 mrad)
DURATION = 3.0  # s per swing
HELD = {"theta1": -math.pi}
TRUTH_FACTOR = 1.3  # b2_true = 1.3 x nominal; the fit starts at nominal


def _b2(spec) -> float:
    return float(spec.joint("theta2").damping[0])


def _set_b2(spec, value: float) -> None:
    damping = list(spec.joint("theta2").damping)  # MuJoCo 4: (a, b, c) of a v + b v|v| + c v^3
    damping[0] = value
    spec.joint("theta2").damping = damping


def _swings(spec, starts: list[tuple[float, float]], *, seed: int) -> list[Experiment]:
    """Noisy free swings from (theta2, dtheta2) starts, simulated on ``spec``."""
    t = time_grid(DURATION)
    n = len(t)
    blank = [
        Experiment(name=f"swing_{i}", kind="free_swing", t=t, u=np.zeros((n, 1)),
                   y=np.tile([-math.pi, a], (n, 1)), fixed=HELD)
        for i, (a, _) in enumerate(starts)
    ]  # fmt: skip
    model = compile_for(spec, blank[0])
    ys = predict(model, blank, initial=[{"theta2": s} for s in starts])
    rng = np.random.default_rng(seed)
    out = []
    for exp, y in zip(blank, ys, strict=True):
        noisy = y.copy()
        noisy[:, 1] += SIGMA * rng.standard_normal(n)
        out.append(Experiment(name=exp.name, kind=exp.kind, t=exp.t, u=exp.u, y=noisy, fixed=HELD))
    return out


def _b2_parameter(start: float) -> FitParameter:
    return FitParameter(name="b2", value=start, lower=0.0, upper=100 * start, scale=start, apply=_set_b2,
                        unit="N m s/rad")  # fmt: skip


@pytest.fixture(scope="module")
def damping_fit():
    from twin.model import load_spec

    spec = load_spec()
    nominal = _b2(spec)
    truth = spec.copy()
    b2_true = TRUTH_FACTOR * nominal
    _set_b2(truth, b2_true)
    starts = [(math.pi / 4, 0.0), (-3 * math.pi / 4, 0.5), (3 * math.pi / 4, -0.3)]
    experiments = _swings(truth, starts, seed=11)
    result = fit(spec, experiments, [_b2_parameter(nominal)], estimate_initial=True,
                 estimate_initial_angles=True, nthread=2)  # fmt: skip
    return result, b2_true, nominal, experiments, starts


def test_fit_recovers_the_damping_within_three_standard_errors(damping_fit):
    result, b2_true, nominal, experiments, _ = damping_fit
    assert not result.interrupted
    b2, sd = result.values["b2"], result.stderr["b2"]
    n = sum(len(e.t) for e in experiments)
    # residual sd is the injected noise: relative sd of the estimate ~ 1/sqrt(2 n) (~1 %)
    assert result.sigma == pytest.approx(SIGMA, rel=5 / math.sqrt(2 * n))
    # the data do determine b2 (sd a few % of it) and the fit left its start (30 % away) ...
    assert sd < 0.05 * b2_true
    assert abs(b2 - nominal) > 10 * sd
    # ... and lands on the truth within the statistical error (marginal over 6 initial states)
    assert abs(b2 - b2_true) < 3 * sd
    assert result.spec.joint("theta2").damping[0] == pytest.approx(b2)


def test_reported_95_percent_interval_covers_the_truth(damping_fit):
    result, b2_true, *_ = damping_fit
    lo, hi = result.intervals["b2"]
    assert lo < b2_true < hi
    # with thousands of residuals Student's t(0.975) is 1.96: the interval is +-1.96 stderr
    half = 0.5 * (hi - lo)
    assert half / result.stderr["b2"] == pytest.approx(1.96, rel=0.01)
    assert result.values["b2"] == pytest.approx(0.5 * (lo + hi))


def test_fit_estimates_each_swing_initial_state(damping_fit):
    result, *_, starts = damping_fit
    assert len(result.initial) == len(starts) == 3  # one estimate per swing
    for init, (angle, velocity) in zip(result.initial, starts, strict=True):
        a, v = init["theta2"]
        # sd of these estimates ~1e-4 rad and ~2e-3 rad/s (derived in the velocity test below)
        assert a == pytest.approx(angle, abs=1e-3)
        assert v == pytest.approx(velocity, abs=0.01)


def test_each_runs_share_of_the_cost_is_its_own_residual(damping_fit):
    """``run_cost`` is what fitted_states compares two starts by, run by run: each run's 0.5 |r|^2
    at the returned point, and together the cost (no priors here)."""
    result, _, _, experiments, _ = damping_fit
    assert len(result.run_cost) == len(experiments) == 3
    for e, y_hat, c in zip(experiments, result.predictions, result.run_cost, strict=True):
        col = e.outputs.index("theta2")
        assert c == pytest.approx(0.5 * float(np.sum((e.y[:, col] - y_hat[:, col]) ** 2)), rel=1e-12)
    assert sum(result.run_cost) == pytest.approx(result.cost, rel=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        (dict(value=1e-4, lower=2e-4, upper=1e-3), "outside its bounds"),
        (dict(value=2e-3, lower=0.0, upper=1e-3), "outside its bounds"),
        (dict(value=1e-4, lower=1e-3, upper=1e-3), "must be <"),
        (dict(value=1e-4, lower=1e-3, upper=0.0), "must be <"),
        (dict(value=math.nan, lower=0.0, upper=1e-3), "not a number"),
        (dict(value=1e-4, lower=0.0, upper=1e-3, scale=0.0), "scale > 0"),
        (dict(value=1e-4, lower=0.0, upper=1e-3, name=""), "empty name"),
    ],
)
def test_fit_parameter_refuses_bad_bounds_and_starts(kwargs, needle):
    args = dict(name="b2", value=1e-4, lower=0.0, upper=1e-3, scale=1e-4, apply=_set_b2)
    args.update(kwargs)
    with pytest.raises(ParameterError, match=needle):
        FitParameter(**args)


def test_fit_parameter_refuses_a_non_callable_apply():
    with pytest.raises(ParameterError, match="not callable"):
        FitParameter(name="b2", value=1e-4, lower=0.0, upper=1e-3, scale=1e-4, apply=None)  # type: ignore[arg-type]


def test_estimate_initial_recovers_an_initial_velocity():
    from twin.model import load_spec

    spec = load_spec()
    start = (math.pi / 3, 0.8)
    experiments = _swings(spec, [start], seed=12)
    result = fit(spec, experiments, [], estimate_initial=True, estimate_initial_angles=True)
    a, v = result.initial[0]["theta2"]
    # Linearized statistics of the two unknowns: Cov = SIGMA^2 (S^T S)^-1 with S the sensitivity of
    # theta2(t) to (angle, velocity), by central differences on the same simulator.
    exp = experiments[0]
    model = compile_for(spec, exp)
    d = 1e-5
    cols = []
    for da, dv in ((d, 0.0), (0.0, d)):
        plus, minus = predict(model, [exp, exp], initial=[{"theta2": (start[0] + da, start[1] + dv)},
                                                         {"theta2": (start[0] - da, start[1] - dv)}])  # fmt: skip
        cols.append((plus[:, 1] - minus[:, 1]) / (2 * d))
    S = np.column_stack(cols)
    sd = SIGMA * np.sqrt(np.diag(np.linalg.inv(S.T @ S)))
    assert abs(a - start[0]) < 4 * sd[0]
    assert abs(v - start[1]) < 4 * sd[1]
    assert sd[1] < 0.05  # the swing does pin the velocity down
    # without estimating it the run starts at the first reading at rest, and fits much worse
    at_rest = fit(spec, experiments, [], estimate_initial=False)
    assert at_rest.initial[0]["theta2"][1] == 0.0
    assert at_rest.sigma > 10 * result.sigma


def test_a_fit_of_initial_states_only_fits_each_run_as_if_alone():
    """Without parameters each run's state is its own small problem (identification.per_run): a
    run's fitted state and prediction are bitwise those of its fit alone, whatever the other runs
    fitted with it, and the batch simulates exactly the steps of the lone fits (a run that has
    stopped is not simulated again). One swing starts from its truth, the other 0.3 rad and
    2 rad/s off: a joint solver would step and stop both together."""
    from twin.model import load_spec

    spec = load_spec()
    starts = [(math.pi / 3, 0.8), (-0.5, -1.5)]
    experiments = _swings(spec, starts, seed=3)
    init = [{"theta2": starts[0]}, {"theta2": (starts[1][0] + 0.3, starts[1][1] + 2.0)}]
    together = fit(spec, experiments, [], estimate_initial=True, estimate_initial_angles=True, initial=init,
                   max_nfev=8, uncertainties=False)  # fmt: skip
    alone = [fit(spec, [e], [], estimate_initial=True, estimate_initial_angles=True, initial=[x], max_nfev=8,
                 uncertainties=False) for e, x in zip(experiments, init, strict=True)]  # fmt: skip
    for k, one in enumerate(alone):
        assert together.initial[k] == one.initial[0]
        assert np.array_equal(together.predictions[k], one.predictions[0])
        assert together.run_cost[k] == one.run_cost[0]
    assert together.steps == sum(one.steps for one in alone)
    # the run started off its truth is fitted back to it: its angle within 5 readings' noise (SIGMA)
    a, v = together.initial[1]["theta2"]
    assert abs(a - starts[1][0]) < 0.01 and abs(v - starts[1][1]) < 0.05



def test_a_resumed_fit_starts_at_the_cost_of_the_states_it_resumes_from():
    """A fit resumed from another's states (``resumed``) starts where they are, a velocity near its
    bound too: with no iteration its predictions are the simulation from those states, so a polish
    of a fit never starts above it. Otherwise a start is moved inside 0.9 of the bound."""
    from identification.objective import _VELOCITY_BOUND
    from twin.model import load_spec

    spec = load_spec()
    experiments = _swings(spec, [(math.pi / 3, 0.8)], seed=5)
    given = [{"theta2": (math.pi / 3, 0.97 * _VELOCITY_BOUND)}]
    kw = dict(estimate_initial=True, estimate_initial_angles=True, initial=given, max_nfev=0, uncertainties=False)
    at = fit(spec, experiments, [], resumed=True, **kw)
    assert at.initial[0]["theta2"] == given[0]["theta2"]
    assert np.array_equal(at.predictions[0], predict(compile_for(spec, experiments[0]), experiments, initial=given)[0])
    assert fit(spec, experiments, [], **kw).initial[0]["theta2"][1] == pytest.approx(0.9 * _VELOCITY_BOUND)


def test_a_fit_of_initial_states_only_reports_progress_per_step_of_its_slowest_run():
    """The per-run fit calls its progress callback as a joint fit does, once per step (of the
    slowest run still iterating): at most max_nfev times, the step count rising, so a progress
    bar over max_nfev iterations never runs past its end."""
    from twin.model import load_spec

    spec = load_spec()
    starts = [(math.pi / 3, 0.8), (-0.5, -1.5)]
    experiments = _swings(spec, starts, seed=3)
    init = [{"theta2": (a + 0.3, v + 2.0)} for a, v in starts]
    seen: list[int] = []
    fit(spec, experiments, [], estimate_initial=True, estimate_initial_angles=True, initial=init, max_nfev=4,
        uncertainties=False, progress=lambda k, _cost: seen.append(k))  # fmt: skip
    assert seen and seen == sorted(set(seen)) and seen[-1] <= 4, seen

def test_fit_refuses_duplicate_parameters_and_no_data():
    from twin.model import load_spec

    spec = load_spec()
    p = _b2_parameter(4e-5)
    exps = _swings(spec, [(0.5, 0.0)], seed=13)
    with pytest.raises(ParameterError, match="duplicate"):
        fit(spec, exps, [p, p])
    with pytest.raises(ValueError, match="no experiments"):
        fit(spec, [], [p])



def test_a_delay_fit_crosses_whole_timesteps():
    """An actuator delay's history buffer grows by one sample each time the delay crosses a whole
    timestep (twin.effects), and with it MuJoCo's state. A fit from 11 ms to a true 20 ms crosses
    12.5, 15 and 17.5 ms: with the simulation's MjData cached per model structure and the state size
    left out of the key, a model past 12.5 ms ran on the shorter buffer (or failed on the state size)
    and the fit stopped there (seen in a candidate refit: delay 12.5 ms, train error 88 noise
    variances; started at exactly 20 ms it crashed). Noise-free step
    response, so the fit must land on the truth to the LM's own tolerance, far below 1 %."""
    from twin.effects import add_effect, effect_value
    from twin.model import load_spec

    t = time_grid(1.0)
    u = np.where(t >= 0.2, 0.1, 0.0)[:, None]
    blank = Experiment(name="step", kind="step", t=t, u=u, y=np.tile([-math.pi, 0.0], (len(t), 1)),
                       fixed={"theta2": 0.0})  # fmt: skip
    truth = load_spec()
    add_effect(truth, "delay", 0.02, joint="motor")
    y = predict(compile_for(truth, blank), [blank])[0]
    run = Experiment(name="step", kind="step", t=t, u=u, y=y, fixed={"theta2": 0.0})
    start = load_spec()
    add_effect(start, "delay", 0.011, joint="motor")
    delay = FitParameter(name="delay", value=0.011, lower=1e-3, upper=0.05, scale=0.01, unit="s",
                         apply=lambda s, v: add_effect(s, "delay", v, joint="motor"))  # fmt: skip
    result = fit(start, [run], [delay], max_nfev=20, nthread=1)
    assert effect_value(result.spec, "delay", joint="motor") == pytest.approx(0.02, rel=1e-3)


def test_a_rejected_trial_stops_simulating_without_changing_the_steps_taken(monkeypatch):
    """A trial whose cost passes the acceptance bound on the runs simulated so far is rejected
    there: every run adds a square, so the rest cannot bring it back. The fit must take exactly
    the steps it takes when every trial is simulated to the end, on fewer simulated steps."""
    import identification.objective as objective
    from twin.model import load_spec

    spec = load_spec()
    truth = spec.copy()
    _set_b2(truth, TRUTH_FACTOR * _b2(spec))
    starts = [(a, 0.0) for a in np.linspace(-2.5, 2.5, 6)]
    experiments = _swings(truth, starts, seed=5)
    far = 5.0 * _b2(spec)  # from here several Gauss-Newton steps overshoot: 18 evaluations, 10 Jacobians

    def run():
        return fit(spec, experiments, [_b2_parameter(far)], estimate_initial=True, max_nfev=12, nthread=1,
                   uncertainties=False)  # fmt: skip

    cut = run()
    monkeypatch.setattr(objective, "TRIAL_CHUNKS", 1)  # one chunk: every trial simulated to the end
    whole = run()
    assert cut.message.startswith("converged") and cut.nfev > cut.njev + 1  # trials were rejected
    assert cut.values == whole.values and cut.cost == whole.cost and cut.njev == whole.njev
    assert len(cut.predictions) == len(whole.predictions) == len(experiments)
    assert all(np.array_equal(a, b) for a, b in zip(cut.predictions, whole.predictions, strict=True))
    assert cut.steps < whole.steps, (cut.steps, whole.steps)


def test_a_fit_is_the_same_bit_for_bit_on_one_thread_and_on_two():
    """A pool's refits simulate on two threads (identification.diagnosis.executor), and the
    decisions must not depend on where a refit runs: a batched rollout computes each row alone, so
    a fit with parameters, states, rejected trials and Broyden updates takes the same steps to the
    same bits on either thread count."""
    from twin.model import load_spec

    spec = load_spec()
    truth = spec.copy()
    _set_b2(truth, TRUTH_FACTOR * _b2(spec))
    experiments = _swings(truth, [(a, 0.0) for a in np.linspace(-2.5, 2.5, 6)], seed=5)
    one, two = (fit(spec, experiments, [_b2_parameter(5.0 * _b2(spec))], estimate_initial=True, max_nfev=6,
                    nthread=n, uncertainties=False) for n in (1, 2))  # fmt: skip
    assert one.njev > 1 and one.nfev > one.njev  # Jacobians, Broyden steps and trials ran
    assert one.values == two.values and one.cost == two.cost and one.initial == two.initial
    assert len(one.predictions) == len(experiments) == 6
    assert all(np.array_equal(a, b) for a, b in zip(one.predictions, two.predictions, strict=True))


def test_an_infeasible_trial_is_never_accepted_in_a_weighted_fit():
    """Residuals in noise units (weights 1/SIGMA) of a start far from the data exceed any penalty in
    radians: an infeasible trial point (no physical model there) must cost more than every point
    the solver could accept, whatever the weights, so the fit ends on a feasible point."""
    from twin.model import load_spec

    spec = load_spec()
    nominal = _b2(spec)
    truth = spec.copy()
    _set_b2(truth, TRUTH_FACTOR * nominal)
    experiments = _swings(truth, [(a, 0.0) for a in np.linspace(-2.5, 2.5, 4)], seed=3)
    floor = 3.0 * nominal  # below it there is no model: the descent towards the truth crosses it

    def apply(s, v: float) -> None:
        if v < floor:
            raise ParameterError(f"b2 = {v}: below {floor}")
        _set_b2(s, v)

    b2 = FitParameter(name="b2", value=5.0 * nominal, lower=0.0, upper=100 * nominal, scale=nominal, apply=apply)
    start = fit(spec, experiments, [b2], weights={"theta2": 1.0 / SIGMA}, max_nfev=0, nthread=1, uncertainties=False)
    result = fit(spec, experiments, [b2], weights={"theta2": 1.0 / SIGMA}, max_nfev=10, nthread=1, uncertainties=False)
    n_data = sum(len(e.t) for e in experiments)  # one free output per swing
    assert start.cost > 0.5 * n_data * 10.0**2  # beyond a penalty of 10 rad unweighted
    assert floor <= result.values["b2"] < 5.0 * nominal and result.cost < start.cost


def test_the_sparse_broyden_update_meets_each_block_secant_and_keeps_the_zeros():
    """Schubert's update: each block of rows reproduces its own residual change over the step,
    columns a block does not depend on stay exactly zero, and a block the step did not move is
    untouched."""
    from identification.objective import sparse_broyden as _sparse_broyden

    rng = np.random.default_rng(3)
    J = np.zeros((7, 4))
    J[0:4, [0, 1]] = rng.standard_normal((4, 2))  # run 0: parameter 0 and its initial state 1
    J[4:7, [0, 2]] = rng.standard_normal((3, 2))  # run 1: parameter 0 and its initial state 2
    blocks = [(slice(0, 4), np.array([0, 1])), (slice(4, 7), np.array([0, 2])), (slice(7, 7), np.array([3]))]
    dz = np.array([0.3, -0.2, 0.5, 0.0])
    dr = rng.standard_normal(7)
    new = _sparse_broyden(J, dz, dr, blocks)
    assert np.allclose(new[0:4] @ dz, dr[0:4], rtol=0, atol=1e-14)
    assert np.allclose(new[4:7] @ dz, dr[4:7], rtol=0, atol=1e-14)
    assert np.all(new[0:4, [2, 3]] == 0) and np.all(new[4:7, [1, 3]] == 0)
    still = _sparse_broyden(J, np.array([0.0, 0.0, 0.7, 0.0]), dr, blocks[:1])
    assert np.array_equal(still, J)  # run 0's columns did not move: nothing to learn about them
    # least change: the correction is rank one along the step, orthogonal steps see no change
    ortho = np.array([0.2, 0.3])  # orthogonal to dz[[0, 1]] = (0.3, -0.2)
    assert np.allclose(new[0:4][:, [0, 1]] @ ortho, J[0:4][:, [0, 1]] @ ortho, atol=1e-14)


def test_broyden_updates_reach_the_same_minimum_on_fewer_simulated_steps():
    """The same fit with the finite-difference Jacobian on every third iteration only: the
    minimizer of the same cost, so the estimate must agree far inside its standard error (a
    hundredth of it: both stop on ftol = 1e-8 of a cost whose curvature the stderr gives), from a
    start where several iterations are needed; each updated iteration costs one simulation of the
    runs instead of one per variable, so the whole fit simulates fewer steps."""
    from twin.model import load_spec

    spec = load_spec()
    truth = spec.copy()
    _set_b2(truth, TRUTH_FACTOR * _b2(spec))
    starts = [(a, 0.0) for a in np.linspace(-2.5, 2.5, 6)]
    experiments = _swings(truth, starts, seed=5)
    far = 5.0 * _b2(spec)
    every, third = (fit(spec, experiments, [_b2_parameter(far)], estimate_initial=True, max_nfev=30, nthread=1,
                        jacobian_every=k) for k in (1, 3))  # fmt: skip
    assert every.message.startswith("converged") and third.message.startswith("converged"), third.message
    assert abs(third.values["b2"] - every.values["b2"]) < 0.01 * every.stderr["b2"]
    assert third.cost == pytest.approx(every.cost, rel=1e-6)
    assert third.njev < every.njev and third.steps < every.steps, (third.steps, every.steps)
    with pytest.raises(ParameterError, match="jacobian_every"):
        fit(spec, experiments, [_b2_parameter(far)], jacobian_every=0)


def test_uncertainties_from_the_last_jacobian_cost_no_simulation_and_match_a_fresh_one():
    """A fit stopped on its iteration budget needs one more Jacobian for its uncertainties;
    ``fresh_jacobian=False`` takes the last one the solver computed instead. Same steps, same
    values; the standard error is close to the fresh one (the Jacobian is taken at most two
    steps before the end, near the minimum), and no run is simulated for it."""
    from twin.model import load_spec

    spec = load_spec()
    truth = spec.copy()
    _set_b2(truth, TRUTH_FACTOR * _b2(spec))
    starts = [(a, 0.0) for a in np.linspace(-2.5, 2.5, 4)]
    experiments = _swings(truth, starts, seed=7)

    def run(fresh: bool):
        return fit(spec, experiments, [_b2_parameter(2.0 * _b2(spec))], estimate_initial=True, max_nfev=4,
                   nthread=1, fresh_jacobian=fresh)  # fmt: skip

    fresh, last = run(True), run(False)
    assert fresh.message == "maximum number of iterations reached"  # the budget stopped it
    assert last.values == fresh.values and last.cost == fresh.cost
    assert last.njev == fresh.njev - 1 and last.steps < fresh.steps
    assert math.isfinite(last.stderr["b2"]) and last.stderr["b2"] > 0
    assert last.stderr["b2"] == pytest.approx(fresh.stderr["b2"], rel=0.1)


def test_a_backlash_play_at_a_stop_is_fitted_as_part_of_the_initial_state():
    """A run that starts with link 1 against one stop of its backlash (as a window cut from a
    driven run does) is fitted as such: the play is a state of the drive, so with the initial
    angles it is estimated too (a fraction of the gap in [-1, 1], started centred), and the fit
    ends at the noise. The sensor reads the link's angle whatever the play."""
    from identification.experiments import compile_for
    from twin.effects import add_effect
    from twin.model import load_spec

    spec = load_spec()
    add_effect(spec, "backlash", 0.04, joint="theta1")
    t = time_grid(0.5)
    u = np.full((len(t), 1), 0.2)
    blank = Experiment(name="step", kind="step", t=t, u=u, y=np.zeros((len(t), 2)))
    (y,) = predict(compile_for(spec, blank), [blank], initial=[{"theta1": (0.2, 0.0, 1.0), "theta2": (0.1, 0.0)}])
    assert y[0, 0] == pytest.approx(0.2, abs=1e-9)
    run = Experiment(name="step", kind="step", t=t, u=u, y=y + SIGMA * np.random.default_rng(2).standard_normal(y.shape))
    result = fit(spec, [run], [], estimate_initial=True, estimate_initial_angles=True,
                 weights={"theta1": 1 / SIGMA, "theta2": 1 / SIGMA}, max_nfev=15, nthread=1, uncertainties=False)  # fmt: skip
    assert result.initial[0]["theta1"][2] > 0.9  # against the upper stop
    n = y.size
    # white noise: chi2 = n within 3 sigma of its sampling spread sqrt(2 n), plus one per fitted state (5)
    assert 2 * result.cost < n + 3 * math.sqrt(2 * n) + 5


@pytest.mark.parametrize(
    ("u", "state"),
    [(0.3, {"theta1": (0.2, 1.5, -0.8), "theta2": (0.1, -2.0)}), (-0.3, {"theta1": (0.2, 1.0, 1.0), "theta2": (0.1, 1.0)})],
    ids=["sine, play near the lower stop", "push back, play at the upper stop"],
)
def test_a_window_moving_through_its_backlash_gap_is_started_from_the_best_play(u, state):
    """A window cut from a driven run (0.5 s, link 1 moving, the link somewhere in a 0.04 rad gap,
    the lab's sensor noise of 1.5 mrad): from the play centred the initial-state fit of the
    diagnosis's x0 scores (identification.compare.INITIAL_ITERATIONS iterations) ends several
    noise variances per sample above the noise; identification.compare.fitted_states also starts it
    at the best of a grid across the gap and ends at the noise, chi2 = n within 3 sigma of its
    sampling spread sqrt(2 n), plus one per fitted state (5), its play within 0.1 of the truth's
    (the grid is 0.25 apart)."""
    from identification.compare import INITIAL_ITERATIONS, fitted_states
    from twin.effects import add_effect
    from twin.model import load_spec

    sigma = 1.5e-3
    spec = load_spec()
    add_effect(spec, "backlash", 0.04, joint="theta1")
    t = time_grid(0.5)
    command = (u * np.sin(2 * np.pi * t) if u > 0 else np.full(len(t), u))[:, None]
    blank = Experiment(name="window", kind="sine", t=t, u=command, y=np.zeros((len(t), 2)))
    (y,) = predict(compile_for(spec, blank), [blank], initial=[state])
    run = Experiment(name="window", kind="sine", t=t, u=command,
                     y=y + sigma * np.random.default_rng(2).standard_normal(y.shape))  # fmt: skip
    weights = {"theta1": 1 / sigma, "theta2": 1 / sigma}
    n = y.size
    noise = n + 3 * math.sqrt(2 * n) + 5
    centred = fit(spec, [run], [], estimate_initial=True, estimate_initial_angles=True, weights=weights,
                  max_nfev=INITIAL_ITERATIONS, nthread=1, uncertainties=False)  # fmt: skip
    assert 2 * centred.cost > 3 * noise
    states, (y_hat,) = fitted_states(spec, [run], weights=weights, nthread=1)
    assert float(np.sum(((run.y - y_hat) / sigma) ** 2)) < noise
    assert states[0]["theta1"][2] == pytest.approx(state["theta1"][2], abs=0.1)


def test_the_play_scan_of_fitted_states_runs_only_on_the_runs_with_a_play(monkeypatch):
    """fitted_states's second start (the play scanned across the gap) is fitted on the runs whose
    backlash joint is free: a free swing with link 1 held has no play, and its second fit would
    repeat its first step for step. Each run's state is its own problem (per_run), so every run
    ends bitwise where the two starts fitted on all the runs put it."""
    from identification import fitting
    from identification.compare import INITIAL_ITERATIONS, fitted_states
    from twin.effects import add_effect
    from twin.model import load_spec

    spec = load_spec()
    add_effect(spec, "backlash", 0.04, joint="theta1")
    swing = _swings(spec, [(math.pi / 3, 0.8)], seed=3)[0]
    t = time_grid(0.5)
    command = (0.3 * np.sin(2 * np.pi * t))[:, None]
    blank = Experiment(name="window", kind="sine", t=t, u=command, y=np.zeros((len(t), 2)))
    (y,) = predict(compile_for(spec, blank), [blank], initial=[{"theta1": (0.2, 1.5, -0.8), "theta2": (0.1, -2.0)}])
    window = Experiment(name="window", kind="sine", t=t, u=command,
                        y=y + SIGMA * np.random.default_rng(2).standard_normal(y.shape))  # fmt: skip
    runs = [swing, window]
    options = {"estimate_initial": True, "estimate_initial_angles": True, "max_nfev": INITIAL_ITERATIONS,
               "nthread": 1, "uncertainties": False}  # fmt: skip
    first, second = fit(spec, runs, [], **options), fit(spec, runs, [], scan_plays=True, **options)
    both = [(b if b_cost < a_cost else a) for a, b, a_cost, b_cost in
            zip(first.initial, second.initial, first.run_cost, second.run_cost, strict=True)]  # fmt: skip
    calls = []
    real = fitting.fit
    monkeypatch.setattr(fitting, "fit", lambda s, exps, *a, **kw: calls.append(
        (kw.get("scan_plays", False), [e.name for e in exps])) or real(s, exps, *a, **kw))  # fmt: skip
    states, _ = fitted_states(spec, runs, nthread=1)
    assert calls == [(False, ["swing_0", "window"]), (True, ["window"])]
    assert states == [dict(s) for s in both]
