"""diagnose on data with hidden effects: the missing effect is named and its size recovered.

The fitting model is the virtual lab's true plant with the hidden effect removed (its parameters
exact), so what is tested is the diagnosis, not the identification (tests/test_demo.py runs the
whole path with staged identification). The default suite checks the decision rule on made-up
refits and one reduced search; the full matrix (every effect the lab can hide, seeds, sizes,
weaker effects, two and three hidden effects) is marked slow.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from identification.dataset import load_dataset
from identification.diagnose import as_dict, diagnose, report_sections, sparse_discrepancy, summary_lines
from identification.diagnosis.candidate import Candidate, candidates_for
from identification.diagnosis.executor import Executor
from identification.diagnosis.noise import Scores, noise_floor, score
from identification.diagnosis.refit import Refit, best_of
from identification.diagnosis.search import search
from identification.diagnosis.select import (
    ALPHA,
    Decision,
    Reason,
    critical,
    decide,
    floor_band,
    lr_statistic,
)
from identification.lab import make_lab_dataset, truth_paths
from twin.effects import EFFECTS, add_effect, effect_value, effects_present
from twin.model import load_spec


def _lab(tmp_path, effects, *, seed, joints=None):
    out = make_lab_dataset(tmp_path / "data", effects=effects, effect_joints=joints, seed=seed)
    _, truth_xml = truth_paths(out)
    truth = load_spec(truth_xml)
    model = truth.copy()
    for name, joint, _value in effects_present(model):
        add_effect(model, name, 0.0, joint=joint)
    return list(load_dataset(out).experiments), truth, model


def test_noise_floor_matches_the_lab_sensor(tmp_path):
    exps, _, _ = _lab(tmp_path, {}, seed=3)
    floor = noise_floor(exps)
    assert set(floor) == {"theta1", "theta2"}
    # 12-bit ADC over 2 pi (lsb 1.53e-3 rad, lsb^2/12) plus 1 mV noise (1.28e-3 rad): 1.35e-3 rad
    lsb = 2 * math.pi / 4096
    expected = math.hypot(lsb / math.sqrt(12), 0.001 * 2 * math.pi / 4.9)
    for sigma in floor.values():
        assert sigma == pytest.approx(expected, rel=0.25)



def test_relative_weights_are_exactly_one_for_alike_sensors():
    """Floors equal but for round-off weigh exactly 1 (a staged refit then fits in rad, bit for bit);
    a sensor twice as noisy weighs half."""
    from identification.diagnosis.noise import relative_weights

    assert relative_weights({"theta1": 0.0015256337803262324, "theta2": 0.0015256337803263773}) == {
        "theta1": 1.0, "theta2": 1.0}
    assert relative_weights({"theta1": 1e-4, "theta2": 2e-4}) == {"theta1": 1.0, "theta2": 0.5}


def test_score_counts_noise_units():
    from identification.experiments import Experiment

    t = np.arange(0, 1, 0.005)
    rng = np.random.default_rng(0)
    y = np.column_stack([np.sin(t), np.cos(t)])
    e = Experiment(name="a", kind="other", t=t, u=np.zeros((len(t), 1)), y=y + 0.01 * rng.standard_normal(y.shape))
    s = score([e], [y], {"theta1": 0.01, "theta2": 0.01})
    assert s.n == 2 * len(t)
    # white noise of the stated sd: chi2 / n = 1 within its spread sqrt(2 / n) = 0.07 (3 sigma)
    assert s.mse == pytest.approx(1.0, abs=3 * math.sqrt(2 / s.n))
    assert s.tau == pytest.approx(1.0, abs=0.5)  # white: no correlation time


def test_correlated_residuals_count_fewer_effective_samples():
    from identification.experiments import Experiment

    t = np.arange(0, 4, 0.005)
    y = np.column_stack([np.sin(t), np.cos(t)])
    e = Experiment(name="a", kind="other", t=t, u=np.zeros((len(t), 1)), y=y + 0.05 * np.sin(3 * t)[:, None])
    s = score([e], [y], {"theta1": 0.01, "theta2": 0.01})
    assert s.tau > 20  # a slow model error, not noise
    assert s.n_eff < s.n / 20


def _scores(mse: float, *, n: int = 20000, tau: float = 1.0) -> Scores:
    return Scores(chi2=mse * n, n=n, tau=tau, mean_nrmse=0.01, nrmse={})


def _refit(effect, joint, *, train, test=None, value=1e-3, typical=(2e-4, 4e-3), prior_z=None):
    added = Candidate(effect, joint, typical) if effect else None
    return Refit(added=added, value=value if effect else math.nan, stderr=1e-5 if effect else math.nan,
                 effects=(), parameters={"mass@link1": 0.2}, prior_z=prior_z or {"mass@link1": 0.0},
                 ratio={"mass@link1": 1.0}, train=_scores(train), test=_scores(test if test is not None else train),
                 cost=_scores(train).chi2, xml="")  # fmt: skip


def test_a_round_scores_the_null_and_the_accepted_refit_on_the_test_windows_only(monkeypatch):
    """The decision reads the test windows of two refits: the others are not scored there, and
    without an accepted effect only the null is."""
    from dataclasses import replace

    from identification.diagnosis import search as search_module

    scored = []

    def fake_tested(refit, data, **_):
        scored.append(refit.label)
        return refit if refit.test is not None else replace(refit, test=_scores(1.0))

    monkeypatch.setattr(search_module, "tested", fake_tested)
    unscored = lambda r: replace(r, test=None)  # noqa: E731
    null = unscored(_refit(None, "", train=2.0))
    strong = unscored(_refit("backlash", "theta1", train=1.0, value=0.03, typical=(5e-3, 0.1)))
    weak = unscored(_refit("dry_friction", "theta2", train=2.0))  # LR 0
    out_null, out = search_module._tested(null, [strong, weak], data=None, quiet=True)
    assert scored == ["parameters only", "backlash@theta1"]
    assert out_null.test is not None and out[0].test is not None and out[1].test is None
    scored.clear()
    out_null, out = search_module._tested(null, [weak], data=None, quiet=True)
    assert scored == ["parameters only"] and out[0].test is None


def test_a_staged_refit_starts_at_the_scale_of_its_start_model():
    """The data fix the combinations only up to one common scale (identification.staged), and the
    start model sets it: a null moved along that invariance (every combination and km x0.7) gives
    a candidate's stages the start model's combinations, km included, and keeps its effects."""
    from identification.diagnosis.refit import start_combinations
    from identification.fitting import write_identifiable
    from twin.parameters import read_identifiable, read_parameters

    reference = load_spec()
    moved = reference.copy()
    ident = read_identifiable(moved)
    scaled = replace(ident, **{n: 0.7 * getattr(ident, n) for n in ("P1", "P2", "P3", "g1", "g2", "b1", "b2", "km")})
    write_identifiable(moved, scaled, read_parameters(moved))
    add_effect(moved, "dry_friction", 3e-4, joint="theta2")
    out = start_combinations(moved, reference)
    got, want = read_identifiable(out).as_dict(), ident.as_dict()
    assert got.keys() == want.keys()
    for name, value in want.items():
        assert got[name] == pytest.approx(value, rel=1e-9), name
    assert effect_value(out, "dry_friction", joint="theta2") == pytest.approx(3e-4)


def test_the_accepted_refit_is_refitted_from_its_end_and_the_lower_cost_kept(monkeypatch):
    """Only the refit the test accepts is refitted again, from its own end (its model, size and
    states); the result replaces it when its MAP cost is lower, its ratios still from the model the
    winner started from; a refit that does no better leaves the winner as it was."""
    from dataclasses import replace

    from identification.diagnosis import search as search_module
    from identification.diagnosis.refit import Estimator, RefitTask

    null = _refit(None, "", train=2.0)
    strong = replace(_refit("backlash", "theta1", train=1.0, value=0.03, typical=(5e-3, 0.1)), xml="<winner/>",
                     ratio={"mass@link1": 2.0}, initial=({"theta1": (0.1, 0.0)},))  # fmt: skip
    weak = _refit("dry_friction", "theta2", train=2.0)
    like = [RefitTask("<null/>", None, "<ref/>", None, 8, Estimator.STAGED, initial=null.initial, from_model=False)]
    sent = []

    class Fake:
        def __init__(self, out):
            self.out = out

        def map(self, fn, tasks, on_done=None):
            sent.extend(tasks)
            return [self.out]

    better = replace(strong, value=0.031, cost=strong.cost - 100.0, ratio={"mass@link1": 1.5})
    monkeypatch.setattr(search_module, "run_refits", lambda ex, tasks, on_done=None: ex.map(None, tasks))
    out = search_module._polished(null, [strong, weak], like, Fake(better), quiet=True)
    (task,) = sent
    assert (task.xml, task.added, task.size, task.initial, task.from_model) == (
        "<winner/>", strong.added, 0.03, strong.initial, True)
    assert out[0].value == 0.031 and out[0].ratio == {"mass@link1": 3.0} and out[1] is weak
    worse = replace(strong, value=0.02, cost=strong.cost + 1.0)
    assert search_module._polished(null, [strong, weak], like, Fake(worse), quiet=True)[0] is strong
    sent.clear()
    assert search_module._polished(null, [weak], like, Fake(better), quiet=True) == [weak] and not sent


def test_the_screen_statistic_is_the_likelihood_ratio_of_the_refit_it_predicts():
    """On a linear problem the screen's step is the refit: its statistic must be that refit's LR
    (select.lr_statistic), however far from the noise floor the null sits (here 40 noise variances
    per sample, where the chi2 drop over tau alone would be 40 times the LR)."""
    from identification.diagnosis.screen import projector, screen_one
    from identification.diagnosis.select import lr_statistic

    rng = np.random.default_rng(4)
    n = 4000
    J = rng.standard_normal((n, 3))
    signature = rng.standard_normal(n)
    r = np.sqrt(40.0) * rng.standard_normal(n) + 0.3 * signature
    Q = projector(J)
    r -= Q @ (Q.T @ r)  # the null at its least-squares optimum: r orthogonal to its Jacobian
    null = Scores(chi2=float(r @ r), n=n, tau=1.0, mean_nrmse=0.1, nrmse={})
    cand = Candidate("dry_friction", "theta2", (1e-4, 1e-3))
    probes = [(v, r - (v / 1e-3) * signature) for v in (2e-4, 5e-4, 8e-4)]  # r(v) = r - (v / v0) g
    sc = screen_one(cand, probes, r, Q, null.n_eff)
    g = signature - Q @ (Q.T @ signature)
    best = r - (float(g @ r) / float(g @ g)) * g  # the exact refit: the null's columns and the effect's
    refit_scores = Scores(chi2=float(best @ best), n=n, tau=1.0, mean_nrmse=0.1, nrmse={})
    assert sc.statistic == pytest.approx(lr_statistic(null, 0.0, refit_scores, 0.0), rel=1e-9)
    assert sc.statistic < sc.drop / 30  # the drop in noise units is not the statistic
    assert sc.size == pytest.approx(1e-3 * float(g @ r) / float(g @ g), rel=1e-9)



def test_the_screen_sees_a_signed_effect_below_zero():
    """A sensor offset takes either sign: a negative one is screened (probes at both signs) and its
    refit starts at the negative step; an effect that is a size (dry friction) has no step there."""
    from identification.diagnosis.screen import probe_sizes, projector, screen_one
    from identification.diagnosis.search import start_size

    rng = np.random.default_rng(5)
    n = 4000
    J = rng.standard_normal((n, 3))
    signature = rng.standard_normal(n)
    Q = projector(J)
    r = rng.standard_normal(n) - 0.3 * signature  # the data lie at v = -0.3 v0 along the signature
    r -= Q @ (Q.T @ r)

    def probes(cand):
        return [(v, r - (v / cand.typical[1]) * signature) for v in probe_sizes(cand)]

    offset = Candidate("sensor_offset", "theta2", (0.005, 0.1))
    assert any(v < 0 for v in probe_sizes(offset))
    sc = screen_one(offset, probes(offset), r, Q, float(n))
    g = signature - Q @ (Q.T @ signature)
    assert sc.size == pytest.approx(0.1 * float(g @ r) / float(g @ g), rel=1e-9)
    assert sc.size < 0 and start_size(sc) == sc.size
    assert sc.statistic > 100  # 0.09 n of drop in a chi2 of about 1.09 n
    friction = Candidate("dry_friction", "theta2", (1e-4, 1e-3))
    assert all(v > 0 for v in probe_sizes(friction))
    assert screen_one(friction, probes(friction), r, Q, float(n)).statistic == 0.0

def test_a_decision_says_when_the_accepted_effect_leaves_the_residual_above_the_floor():
    from identification.diagnosis.select import floor_band
    from identification.diagnosis.text import describe

    null = _refit(None, "", train=1.50)
    # 20000 white samples of one signal: noise reaches 1 + 2.78 sqrt(2 / 20000) = 1.028
    band = floor_band(_scores(1.0))
    assert band == pytest.approx(1.0 + 2.7822 * math.sqrt(2 / 20000), rel=1e-4)
    partial = decide(null, [_refit("backlash", "theta1", train=1.20, test=1.20, value=0.03, typical=(5e-3, 0.1))],
                     _scores(1.5))  # fmt: skip
    assert partial.missing and partial.above_floor_after
    assert partial.after_mse == pytest.approx(1.20) and partial.after_band == pytest.approx(band)
    assert "still above the noise floor" in describe(partial)
    whole = decide(null, [_refit("backlash", "theta1", train=1.01, test=1.01, value=0.03, typical=(5e-3, 0.1))],
                   _scores(1.5))  # fmt: skip
    assert whole.missing and not whole.above_floor_after
    assert "still above" not in describe(whole)
    assert not decide(null, [], _scores(1.5)).above_floor_after  # no effect accepted: nothing to say


def test_one_test_names_the_effect_that_passes_it():
    null = _refit(None, "", train=1.10)
    # LR = n ln(1.10 / 1.05) = 930 for the friction, well past the 9.0 of ALPHA; the drag's 97 too, but less
    friction = _refit("dry_friction", "theta2", train=1.05)
    drag = _refit("quadratic_drag", "theta2", train=1.095, typical=(1e-6, 1e-4), value=1e-5)
    d = decide(null, [drag, friction], _scores(1.10))
    assert d.reason is Reason.EFFECT_MISSING
    assert (d.effect, d.joint) == ("dry_friction", "theta2")
    assert d.statistic == pytest.approx(20000 * math.log(1.10 / 1.05), rel=1e-9)
    assert d.threshold == pytest.approx(critical(1)) and critical(1) == pytest.approx(9.0, abs=0.01)
    assert d.interval[0] < d.size < d.interval[1]


def test_a_candidate_is_credited_only_with_what_it_adds_to_a_refit_of_the_same_budget():
    """The search refits the null's structure as it refits the candidates; the test's null is the
    better of the two, so what the refit's iterations gain without any effect is not the effect's."""
    from identification.diagnosis.search import _refits

    class Canned(Executor):
        workers = 1

        def map(self, fn, tasks, on_done=None):
            return [again, friction]

        def close(self):
            pass

    null = _refit(None, "", train=1.10)
    again = _refit(None, "", train=1.0990)  # LR 18.2 over the null: iterations, no effect
    friction = _refit("dry_friction", "theta2", train=1.0988)  # LR 21.8 over the null, 3.6 over again
    fits, refits = _refits(null, [null], [], ["null again"], ["friction"], 1, Canned(), quiet=True)
    test_null = best_of(fits)
    assert test_null is again and refits == [friction]
    assert decide(null, refits, _scores(1.10)).missing  # against the null it started from it would pass
    assert not decide(test_null, refits, _scores(1.10)).missing


def test_a_candidates_refit_without_its_effect_can_be_the_tests_null():
    """A candidate's refit whose effect does nothing (its size negligible, its gain the parameters
    it moved) is, without the effect, a fit of the null's structure better than the null and its
    refit: the test's null is that one, and another candidate is tested against it."""
    from identification.diagnosis.search import _refits

    class Canned(Executor):
        workers = 1

        def map(self, fn, tasks, on_done=None):
            return [again, armature, friction]

        def close(self):
            pass

    null = _refit(None, "", train=1.10)
    again = _refit(None, "", train=1.10)
    moved = _refit(None, "", train=1.0500)  # the armature refit's parameters, the armature removed
    armature = replace(_refit("armature", "theta1", train=1.0499, value=1e-9), without=moved)
    friction = _refit("dry_friction", "theta2", train=1.0490)  # LR 930 over the null, 19 over `moved`
    fits, refits = _refits(null, [null], [], ["again"], ["armature", "friction"], 1, Canned(), quiet=True)
    test_null = best_of(fits)
    assert test_null is moved
    assert decide(test_null, refits, _scores(1.05)).missing
    assert 18 < decide(test_null, refits, _scores(1.05)).statistic < 20


def test_without_added_removes_the_effect_and_refits_the_states(tmp_path):
    """without_added: the refit's values with the added effect at size 0 (so its model is the
    null's structure) and the train windows' states re-fitted for it: on a free swing with dry
    friction hidden, the refit with the friction fits better than the same parameters without it."""
    from identification.compare import simulate_experiments
    from identification.diagnosis.refit import Data, Estimator, refit, without_added

    exps, _truth, model = _lab(tmp_path, {"dry_friction": 5e-4}, seed=2)
    runs = [e for e in exps if e.kind == "free_swing"]
    data = Data(tuple(e for e in runs if e.split == "train"), tuple(e for e in runs if e.split == "test"),
                noise_floor(exps))  # fmt: skip
    cand = Candidate.on(model, "dry_friction", "theta2")
    r = refit(model, data, reference=load_spec(), added=cand, size=5e-4, max_nfev=3, held_out=False,
              estimator=Estimator.MAP)  # fmt: skip
    w = without_added(r, data, reference=load_spec(), priors=None)
    assert r.value > 2.5e-4 and w.added is None and effects_present(w.spec) == [] and w.parameters == r.parameters
    assert w.train.chi2 > 2.0 * r.train.chi2
    again = score(data.train, simulate_experiments(w.spec, data.train, initial=w.initial), data.floor)
    assert again.chi2 == pytest.approx(w.train.chi2, rel=1e-9)


def test_a_candidates_refit_without_its_effect_is_polished_to_a_better_fit_of_the_nulls_structure(tmp_path):
    """polished: a dry friction's refit without the friction is a point of the null's structure
    that the friction shaped (link 2's damping fitted beside it); least squares from there, the
    structure held, lowers its cost (the score test's point is the null's optimum), moves no
    effect into the model and reports the residual of the states it gives."""
    from identification.compare import simulate_experiments
    from identification.diagnosis.refit import Data, Estimator, polished, refit, without_added
    from identification.diagnosis.screen import data_residual

    exps, _truth, model = _lab(tmp_path, {"dry_friction": 5e-4}, seed=2)
    runs = [e for e in exps if e.kind == "free_swing"]
    data = Data(tuple(e for e in runs if e.split == "train"), tuple(e for e in runs if e.split == "test"),
                noise_floor(exps))  # fmt: skip
    r = refit(model, data, reference=load_spec(), added=Candidate.on(model, "dry_friction", "theta2"), size=5e-4,
              max_nfev=3, held_out=False, estimator=Estimator.MAP)  # fmt: skip
    w = without_added(r, data, reference=load_spec(), priors=None)
    p = polished(w, data, reference=load_spec(), priors=None, max_nfev=3)
    assert p.cost < 0.9 * w.cost and p.added is None and effects_present(p.spec) == []
    at_states = data_residual(data.train, simulate_experiments(p.spec, data.train, initial=p.initial), data.floor)
    assert p.residual is not None and np.allclose(p.residual[: len(at_states)], at_states, rtol=0,
                                                  atol=1e-9 * np.abs(at_states).max())  # fmt: skip


def test_a_candidates_windows_start_from_the_better_of_the_nulls_states_and_their_readings(tmp_path):
    """started_states: on driven runs with a backlash hidden, the states fitted on the model without
    it are a poor start for the model with it (the rigid drive's states took up the play); each
    window's better of those and of its own readings, fitted on the model with the backlash,
    scores the true model within a few noise variances, a tenth of the null's states' score."""
    from identification.compare import simulate_experiments
    from identification.diagnosis.refit import Data, estimated_initial, started_states, states_fitted

    exps, truth, model = _lab(tmp_path, {"backlash": 0.03}, seed=12)
    runs = [e for e in exps if e.kind in ("chirp", "sine")]
    data = Data(tuple(e for e in runs if e.split == "train"), tuple(e for e in runs if e.split == "test"),
                noise_floor(exps))  # fmt: skip
    null_states = estimated_initial(model, data)
    held = score(data.train, states_fitted(truth, data, null_states).predictions, data.floor)
    best = started_states(model, data, added=Candidate.on(model, "backlash", "theta1"), size=0.03,
                          initial=null_states)  # fmt: skip
    started = score(data.train, simulate_experiments(truth, data.train, initial=best), data.floor)
    assert started.mse < 5.0 and started.mse < held.mse / 10.0, (started.mse, held.mse)


def test_an_improvement_within_the_noise_is_not_an_effect():
    null = _refit(None, "", train=1.0)
    tiny = _refit("dry_friction", "theta2", train=1.0 - 4.0 / 20000)  # LR 4: chance for one more parameter
    d = decide(null, [tiny], _scores(1.0))
    assert d.reason is Reason.AT_NOISE_FLOOR
    assert d.effect is None and math.isnan(d.size)


def test_a_negligible_size_is_not_an_effect_whatever_it_gains():
    null = _refit(None, "", train=1.5)
    small = _refit("dry_friction", "theta2", train=1.2, value=0.4 * 2e-4)  # below half the range's low end
    assert decide(null, [small], _scores(1.5)).reason is not Reason.EFFECT_MISSING


def test_correlated_residuals_need_a_larger_drop():
    """The same drop of the chi2 that passes on white residuals fails when they are 100 samples correlated."""
    null_white = _refit(None, "", train=1.10)
    null_slow = replace(null_white, train=_scores(1.10, tau=100.0))
    friction = _refit("dry_friction", "theta2", train=1.099)
    assert decide(null_white, [friction], _scores(1.10)).missing  # LR 18
    assert not decide(null_slow, [friction], _scores(1.10)).missing  # LR 0.18


def test_the_simpler_nested_effect_is_kept_unless_the_test_prefers_the_general():
    null = _refit(None, "", train=1.2)
    dry = _refit("dry_friction", "theta2", train=1.05)
    stat = _refit("static_friction", "theta2", train=1.0498)  # LR against dry: 20000 ln(1.05/1.0498) = 3.8
    d = decide(null, [stat, dry], _scores(1.2))
    assert d.effect == "dry_friction"
    clearly = _refit("static_friction", "theta2", train=1.04)  # LR against dry 190
    assert decide(null, [clearly, dry], _scores(1.2)).effect == "static_friction"


def test_a_parameter_beyond_its_prior_is_implausible_when_no_effect_explains_it():
    z = {"inertia@link1": 4.5, "mass@link1": 0.2}
    null = _refit(None, "", train=1.3, test=1.3, prior_z=z)
    d = decide(null, [_refit("armature", "theta1", train=1.2999, prior_z=z)], _scores(1.3))
    assert d.reason is Reason.PARAMETERS_IMPLAUSIBLE
    assert d.implausible == (("inertia@link1", 4.5),)
    # the same fit with an effect that passes: the effect is named, the implausible start noted
    d = decide(null, [_refit("delay", "motor", train=1.1, typical=(2e-3, 4e-2), value=0.015)], _scores(1.3))
    assert d.missing and d.implausible == (("inertia@link1", 4.5),)


def test_parameters_off_when_the_refit_alone_explains_the_held_out_error():
    null = _refit(None, "", train=1.0, test=1.0)
    d = decide(null, [], _scores(3.0))
    assert d.reason is Reason.PARAMETERS_OFF
    assert d.statistic > d.threshold


def test_above_the_floor_and_nothing_explains_it_is_unexplained():
    null = _refit(None, "", train=1.5, test=1.5)
    d = decide(null, [_refit("dry_friction", "theta2", train=1.4999)], _scores(1.5))
    assert d.reason is Reason.UNEXPLAINED
    assert d.mse == pytest.approx(1.5) and d.mse > d.floor_band


def test_the_floor_band_is_the_alpha_quantile_of_the_noise_spread():
    from scipy.stats import norm

    s = _scores(1.0, n=20000, tau=2.0)
    assert floor_band(s) == pytest.approx(1.0 + norm.ppf(1 - ALPHA) * math.sqrt(2 / 10000))


def test_candidates_follow_the_library_and_skip_nested_present_effects():
    from twin.effects import add_effect

    spec = load_spec()
    names = {c.label for c in candidates_for(spec)}
    assert {"dry_friction@theta2", "static_friction@theta2", "backlash@theta1", "delay@motor"} <= names
    add_effect(spec, "dry_friction", 5e-4, joint="theta2")
    after = {c.label for c in candidates_for(spec)}
    assert "dry_friction@theta2" not in after and "static_friction@theta2" not in after
    assert len(after) == len(names) - 2


def test_reduced_search_finds_dry_friction_between_the_links(tmp_path):
    """A fast subset of the real path: the free swings and steps, two candidates."""
    exps, truth, model = _lab(tmp_path, {"dry_friction": 5e-4}, seed=1)
    runs = [e for e in exps if e.kind in ("free_swing", "step")]
    cands = [Candidate.on(model, "dry_friction", "theta2"), Candidate.on(model, "quadratic_drag", "theta2")]
    s = search(model, runs, candidates=cands, max_nfev=5, quiet=True)
    assert len(s.screens) == 2 and s.screens[0].candidate.label == "dry_friction@theta2"
    assert s.decision.missing, s.decision
    assert (s.decision.effect, s.decision.joint) == ("dry_friction", "theta2")
    assert s.decision.size == pytest.approx(effect_value(truth, "dry_friction", joint="theta2"), rel=0.15)
    # the held-out residual lowered, to within the noise floor (select.floor_band); on the 0.5 s
    # windows of the free swings the null's median signal is already near it, its mean is not
    d = s.decision
    assert s.accepted is not None and s.accepted.test.mse < s.null.test.mse and d.after_mse <= d.after_band, d


def test_sparse_regression_points_at_a_sign_term_for_dry_friction(tmp_path):
    exps, _, model = _lab(tmp_path, {"dry_friction": 6e-4}, seed=1)
    swings = [e for e in exps if e.kind == "free_swing"][:4]
    from identification.compare import simulate_experiments

    found = sparse_discrepancy(swings, simulate_experiments(model, swings))
    assert found is not None
    assert "sign(v)" in {t.name for t in found.terms}


def test_diagnose_reports_evidence_without_candidates(tmp_path):
    exps, _, model = _lab(tmp_path, {"sensor_deadzone": 0.35}, seed=4, joints={"sensor_deadzone": "theta2"})
    d = diagnose(model, exps, candidates=False, progress=False)
    assert d.search is None
    assert any(j == "theta2" for j, _ in d.flat)
    (band,) = [b for j, b in d.flat if j == "theta2"]
    assert band.lo == pytest.approx(0.47 * math.pi, abs=0.05)
    assert band.hi == pytest.approx(0.47 * math.pi + 0.35, abs=0.08)
    text = "\n".join(summary_lines(d))
    assert "flat readings" in text
    assert as_dict(d)["verdict"] == "candidates not evaluated"
    (where,) = report_sections(d, tmp_path)  # the report says what the text says about the dead zone
    assert any(line.startswith("theta2: flat readings") for line in where.text), where.text


# -- the full matrix (slow) ----------------------------------------------------------------------
LAB_EFFECTS = [
    ("dry_friction", "theta2", 5e-4),
    ("dry_friction", "theta2", 1.5e-3),
    ("dry_friction", "theta1", 0.05),
    ("static_friction", "theta2", 1.5e-3),
    ("backlash", "theta1", 0.03),
    ("backlash", "theta1", 0.06),
    ("quadratic_drag", "theta2", 2e-5),
    ("delay", "motor", 0.02),
    ("delay", "motor", 0.01),
    ("deadband", "motor", 0.05),
    ("sensor_deadzone", "theta2", 0.35),
    ("sensor_offset", "theta1", 0.03),
    ("sensor_offset", "theta2", -0.02),
]
WEAKER = [(e, j, v / 3.0) for e, j, v in LAB_EFFECTS if e not in ("sensor_deadzone",)]
"""Each effect at a third of its size above: harder to see (a dead zone of 0.12 rad is still crossed)."""


def test_every_lab_effect_is_in_the_library():
    assert len(LAB_EFFECTS) == 13
    for effect, joint, _ in LAB_EFFECTS:
        assert effect in EFFECTS and joint in EFFECTS[effect].joints


def _check_recovered(s, truth, effect, joint):
    assert s.decision.missing, s.decision
    assert (s.decision.effect, s.decision.joint) == (effect, joint), s.decision
    assert s.decision.size == pytest.approx(effect_value(truth, effect, joint=joint), rel=0.15)


@pytest.mark.slow
@pytest.mark.parametrize(("effect", "joint", "size"), LAB_EFFECTS)
@pytest.mark.parametrize("seed", [11, 12])
def test_hidden_effect_is_named_and_recovered(tmp_path, effect, joint, size, seed):
    exps, truth, model = _lab(tmp_path, {effect: size}, seed=seed, joints={effect: joint})
    _check_recovered(search(model, exps, quiet=True), truth, effect, joint)


@pytest.mark.slow
@pytest.mark.parametrize(("effect", "joint", "size"), WEAKER)
def test_a_weaker_hidden_effect_is_named_and_recovered(tmp_path, effect, joint, size):
    exps, truth, model = _lab(tmp_path, {effect: size}, seed=13, joints={effect: joint})
    _check_recovered(search(model, exps, quiet=True), truth, effect, joint)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [21, 22, 23])
def test_clean_data_is_at_the_noise_floor(tmp_path, seed):
    exps, _, model = _lab(tmp_path, {}, seed=seed)
    s = search(model, exps, quiet=True)
    assert s.decision.reason is Reason.AT_NOISE_FLOOR, s.decision


@pytest.mark.slow
@pytest.mark.parametrize(
    "hidden",
    [
        {"dry_friction": ("theta2", 5e-4), "backlash": ("theta1", 0.03)},
        {"delay": ("motor", 0.02), "sensor_offset": ("theta1", 0.03)},
        {"dry_friction": ("theta2", 8e-4), "backlash": ("theta1", 0.04), "delay": ("motor", 0.015)},
    ],
    ids=["dry_friction+backlash", "delay+sensor_offset", "three"],
)
def test_hidden_effects_are_found_by_improve(tmp_path, hidden):
    """improve from the true plant without its hidden effects (seed 31): every hidden effect named,
    its size within 15 %, nothing else; the last round names nothing and leaves the held-out
    residual at the noise floor, as ``at_noise_floor`` or as ``parameters_off`` (the refit of the
    model's own structure beats the last joint refit, which stopped on its iteration budget, on the
    held-out runs; that refit is the final model, and its residual is the one compared with the
    floor)."""
    from identification.diagnosis.improve import improve
    effects = {k: v for k, (_, v) in hidden.items()}
    joints = {k: j for k, (j, _) in hidden.items()}
    exps, truth, model = _lab(tmp_path, effects, seed=31, joints=joints)
    result = improve(model, exps, out=tmp_path / "rounds", max_effects=len(hidden), quiet=True)
    found = {(n, j): v for n, j, v in result.effects}
    assert set(found) == {(k, j) for k, (j, _) in hidden.items()}, [r.decision for r in result.rounds]
    for (name, joint), v in found.items():
        assert v == pytest.approx(effect_value(truth, name, joint=joint), rel=0.15), (name, v)
    last = result.rounds[-1].decision
    assert last.reason in (Reason.AT_NOISE_FLOOR, Reason.PARAMETERS_OFF) and last.mse <= last.floor_band, last


@pytest.mark.slow
@pytest.mark.parametrize(("rotor", "seed"), [(0.003, 3), (0.0045, 14)])
def test_a_light_rotor_behind_a_backlash_is_fitted_at_the_timestep_it_needs(tmp_path, rotor, seed):
    """Backlash hidden behind a rotor lighter than the library's (28 % and 42 % of the drive's
    axis inertia against 62 %; RK4 at the twin's 2.5 ms cannot simulate either under the motor's
    damping): improve names the backlash, its shape step fits the rotor at a finer timestep, both
    within 15 %, and the next round is at the noise floor."""
    from identification.diagnosis.improve import improve
    from twin.shapes import shape_of, shape_value

    out = make_lab_dataset(tmp_path / "data", effects={"backlash": 0.03}, shapes={"backlash.rotor": rotor}, seed=seed)
    truth = load_spec(truth_paths(out)[1])
    model = truth.copy()
    add_effect(model, "backlash", 0.0, joint="theta1")
    model.option.timestep = load_spec().option.timestep  # the twin's own integrator step
    result = improve(model, list(load_dataset(out).experiments), out=tmp_path / "rounds", max_effects=1, quiet=True,
                     shapes=True)  # fmt: skip
    first = result.rounds[0]
    assert (first.decision.effect, first.decision.joint) == ("backlash", "theta1"), first.decision
    assert dict(((n, j), v) for n, j, v in result.effects)[("backlash", "theta1")] == pytest.approx(0.03, rel=0.15)
    fit = first.shapes[0]
    assert fit.kept and fit.timestep <= 0.0025 / 2 * (1 + 1e-9), fit  # 0.0045 needs h / 2, 0.003 h / 3
    assert shape_value(first.joint.spec, shape_of("backlash", "rotor"), joint="theta1") == pytest.approx(rotor, rel=0.15)
    assert result.rounds[-1].decision.reason is Reason.AT_NOISE_FLOOR, result.rounds[-1].decision


@pytest.mark.slow
def test_a_stribeck_velocity_not_the_librarys_is_fitted_by_the_shape_step(tmp_path):
    """Static friction on θ2 (breakaway 1.5e-3 N m) whose friction falls to the Coulomb level over
    0.4 rad/s, four times the library's Stribeck velocity: improve names it, its shape step keeps
    the Stribeck velocity within 15 % and the library's bristle deflection (the truth's), and the
    next round is at the noise floor."""
    from identification.diagnosis.improve import improve

    out = make_lab_dataset(tmp_path / "data", effects={"static_friction": 1.5e-3}, effect_joints={"static_friction": "theta2"},
                           shapes={"static_friction.stribeck": 0.4}, seed=5)  # fmt: skip
    model = load_spec(truth_paths(out)[1])
    add_effect(model, "static_friction", 0.0, joint="theta2")
    result = improve(model, list(load_dataset(out).experiments), out=tmp_path / "rounds", max_effects=1, quiet=True,
                     shapes=True)  # fmt: skip
    first = result.rounds[0]
    assert (first.decision.effect, first.decision.joint) == ("static_friction", "theta2"), first.decision
    assert first.decision.size == pytest.approx(1.5e-3, rel=0.15)
    fits = {f.label: f for f in first.shapes}
    assert fits["static_friction.stribeck@theta2"].kept
    assert fits["static_friction.stribeck@theta2"].value == pytest.approx(0.4, rel=0.15)
    assert not fits["static_friction.deflection@theta2"].kept, fits
    assert result.rounds[-1].decision.reason is Reason.AT_NOISE_FLOOR, result.rounds[-1].decision


_ROUNDS_SCRIPT = """
import json, sys
from pathlib import Path
from identification.dataset import load_dataset
from identification.diagnosis.executor import LocalExecutor
from identification.diagnosis.improve import improve
from twin.model import load_spec

def main():
    data, model, out, workers = sys.argv[1], sys.argv[2], Path(sys.argv[3]), int(sys.argv[4])
    exps = list(load_dataset(data).experiments)
    with LocalExecutor(workers) as ex:
        result = improve(load_spec(model), exps, out=out, reference=load_spec(), stated_priors=False, executor=ex,
                         quiet=True)
    print(json.dumps([[r.decision.reason.value, r.decision.effect, r.decision.joint,
                       r.decision.size, r.decision.interval] for r in result.rounds]))

if __name__ == "__main__":
    main()
"""


@pytest.mark.slow
@pytest.mark.parametrize("hidden", [{"dry_friction": 5e-4, "backlash": 0.03}, {"delay": 0.02, "sensor_offset": 0.03}],
                         ids=["demo", "delay+sensor_offset"])  # fmt: skip
def test_the_decisions_do_not_depend_on_blas_threads_or_workers(tmp_path, hidden):
    """improve on one dataset three ways: the default BLAS with 2 workers, one BLAS thread with 2
    workers, one BLAS thread with 1 worker. The decisions, their order and the sizes (within 1 % of
    each interval's half-width) must agree."""
    import json
    import os
    import subprocess
    import sys

    joints = {"sensor_offset": "theta1"} if "sensor_offset" in hidden else None
    _, _, model = _lab(tmp_path, hidden, seed=31, joints=joints)
    from twin.parameters import save_model

    model_path = save_model(model, tmp_path / "model.xml")
    script = tmp_path / "rounds.py"
    script.write_text(_ROUNDS_SCRIPT)
    runs = []
    for k, (threads, workers) in enumerate([(None, 2), ("1", 2), ("1", 1)]):
        env = dict(os.environ)
        if threads:
            env["OPENBLAS_NUM_THREADS"] = threads
        out = subprocess.run([sys.executable, str(script), str(tmp_path / "data"), str(model_path),
                              str(tmp_path / f"r{k}"), str(workers)], env=env, capture_output=True, text=True,
                             check=True)  # fmt: skip
        runs.append(json.loads(out.stdout))
    first = runs[0]
    assert len(first) >= 2
    for other in runs[1:]:
        assert [r[:3] for r in other] == [r[:3] for r in first]
        for a, b in zip(first, other, strict=True):
            if a[0] == "effect_missing":
                half = (a[4][1] - a[4][0]) / 2
                assert abs(a[3] - b[3]) <= 0.01 * half, (a, b)


def test_improve_writes_each_round_and_ctrl_c_keeps_the_finished_ones(tmp_path):
    """improve on the free swings and steps with dry friction hidden: round 1 names it, refits it
    jointly and writes its MJCF; a Ctrl-C after that round (raised from the round callback, as
    the terminal's SIGINT would) returns the finished round, interrupted, with its model on disk."""
    from identification.diagnosis.improve import improve

    exps, truth, model = _lab(tmp_path, {"dry_friction": 5e-4}, seed=1)
    runs = [e for e in exps if e.kind in ("free_swing", "step")]
    seen = []

    def stop(r):
        seen.append(r)
        raise KeyboardInterrupt

    result = improve(model, runs, out=tmp_path / "rounds", effects=["dry_friction", "quadratic_drag"],
                     max_effects=2, max_nfev=5, quiet=True, on_round=stop)  # fmt: skip
    assert result.interrupted and len(result.rounds) == 1 and seen == list(result.rounds)
    (first,) = result.rounds
    assert first.decision.missing and first.decision.effect == "dry_friction"
    assert first.model is not None and first.model.is_file() and result.final == first.model
    assert first.model.name == "model_1_dry_friction.xml"
    size = dict(((n, j), v) for n, j, v in result.effects)[("dry_friction", "theta2")]
    assert size == pytest.approx(effect_value(truth, "dry_friction", joint="theta2"), rel=0.15)
    assert effect_value(load_spec(first.model), "dry_friction", joint="theta2") == pytest.approx(size)
    lo, hi = first.decision.interval  # the joint refit's, every effect's standard error from its Jacobian
    assert first.decision.size == size and lo < size < hi and first.joint.effect_stderr.keys() == {"dry_friction@theta2"}
    # the round's time split by phase: the search's phases within its wall time, then the joint refit
    phases = first.phase_seconds
    assert {"score test", "candidate refits", "test windows", "joint refit"} <= set(phases), phases
    assert sum(first.search.phases.values()) <= first.search.seconds
    assert result.phases == phases


def test_improve_keeps_the_refitted_parameters_when_they_were_off(tmp_path):
    """No effect hidden, link 2's damping 1.6 times the truth's in the model under test: no
    candidate passes, the refit of the model's own structure beats it on the held-out runs
    (``parameters_off``), and improve writes that refit as the final model, its damping back near
    the truth."""
    from dataclasses import replace as with_values

    from identification.diagnosis.improve import improve
    from twin.parameters import read_parameters, write_parameters

    exps, truth, _ = _lab(tmp_path, {}, seed=2)
    runs = [e for e in exps if e.kind in ("free_swing", "step", "chirp")]
    wrong = write_parameters(truth.copy(), with_values(read_parameters(truth), b2=1.6 * read_parameters(truth).b2))
    result = improve(wrong, runs, out=tmp_path / "rounds", effects=["sensor_offset"], max_effects=1, max_nfev=5,
                     quiet=True)  # fmt: skip
    (last,) = result.rounds
    assert last.search.decision.reason is Reason.PARAMETERS_OFF, last.search.decision
    assert last.model is not None and last.model.name == "model_1_parameters.xml" and result.final == last.model
    b2 = read_parameters(load_spec(last.model)).b2
    assert b2 == pytest.approx(read_parameters(truth).b2, rel=0.15)


def test_stated_priors_add_the_map_fit_to_a_rotpend_form_refit():
    """The staged identification alone without stated priors; with them the MAP fit too (it pulls a
    combination that absorbed a missing effect back under the priors); another rig: the MAP fit."""
    from pathlib import Path

    from identification.diagnosis.refit import Estimator, estimators

    shipped = load_spec()
    assert estimators(shipped, stated_priors=False) == (Estimator.STAGED,)
    assert estimators(shipped, stated_priors=True) == (Estimator.STAGED, Estimator.MAP)
    other = load_spec(Path(__file__).parent / "data" / "torque_pendulum.xml")
    assert estimators(other, stated_priors=True) == estimators(other, stated_priors=False) == (Estimator.MAP,)


def test_a_staged_refit_under_stated_priors_pays_for_an_inertia_far_from_its_prior():
    """with_prior_terms: link 1's inertia at 3x its prior centre is 20 prior sd (10 % width) off,
    so the refit's MAP cost rises by at least 20^2 over its data chi2."""
    from identification.diagnosis.refit import with_prior_terms
    from identification.rig_parameters import PriorWidths
    from twin.parameters import to_xml

    shipped = load_spec()
    heavy = shipped.copy()
    body = heavy.body("link1")
    body.inertia = [3 * v for v in body.inertia]
    null = _refit(None, None, train=1.0)
    scored = with_prior_terms(replace(null, xml=to_xml(heavy)), reference=shipped, priors=PriorWidths())
    assert scored.prior_z["inertia@link1"] == pytest.approx(20.0, rel=1e-6)
    assert scored.cost >= null.train.chi2 + 400.0


@pytest.mark.slow
@pytest.mark.parametrize(("delay", "seed"), [(0.012, 41), (0.022, 42)])
def test_a_delay_the_identification_absorbs_is_named_under_the_published_priors(tmp_path, delay, seed):
    """Seed-like runs only (no full-scale PRBS): the staged identification takes a motor transport
    delay into link 1's inertia (P1 several times its published value) and fits to near the noise.
    improve under the published model's priors (the shipped MJCF) flags the inertia as
    implausible and names the delay, its size within 15 %."""
    from identification.diagnosis.improve import improve
    from identification.staged import identify

    out = make_lab_dataset(tmp_path / "data", effects={"delay": delay}, seed=seed)
    exps = [e for e in load_dataset(out).experiments if e.name != "waveform_04"]
    assert len(exps) == 29
    fitted = identify(load_spec(), exps, quiet=True, tables=False).spec
    result = improve(fitted, exps, out=tmp_path / "rounds", reference=load_spec(), max_effects=1, quiet=True)
    first = result.rounds[0].decision
    assert (first.reason, first.effect, first.joint) == (Reason.EFFECT_MISSING, "delay", "motor"), first
    assert first.size == pytest.approx(delay, rel=0.15)
    assert "inertia@link1" in dict(first.implausible), first.implausible


def test_a_candidates_second_start_is_never_far_above_the_model_it_extends(tmp_path):
    """own_start: the refitted model itself with the candidate at its searched size or at a
    negligible one, whichever fits better; with the searched size far too large the negligible one
    is taken, so the polish can start at the null's cost (a nested refit's LR stays >= 0)."""
    from identification.diagnosis.refit import Data, estimated_initial, line_cost, own_start

    exps, truth, _ = _lab(tmp_path, {"dry_friction": 5e-4}, seed=2)
    runs = [e for e in exps if e.kind == "free_swing"]
    data = Data(tuple(e for e in runs if e.split == "train"), tuple(e for e in runs if e.split == "test"),
                noise_floor(exps))  # fmt: skip
    cand = Candidate.on(truth, "quadratic_drag", "theta2")
    base = truth.copy()
    add_effect(base, "quadratic_drag", 4.0 * cand.typical[1], joint="theta2")  # far too large
    initial = estimated_initial(truth, data)
    own, states = own_start(truth, base, data, added=cand, initial=initial)
    assert effect_value(own, "quadratic_drag", joint="theta2") == pytest.approx(cand.typical[0] / 20.0)
    assert effect_value(own, "dry_friction", joint="theta2") == effect_value(truth, "dry_friction", joint="theta2")
    assert set(states) == {e.name for e in data.train}
    cost = line_cost(truth, data, "quadratic_drag", "theta2", initial=initial)
    assert cost(cand.typical[0] / 20.0) < cost(4.0 * cand.typical[1])


@pytest.mark.parametrize("error", ["ParameterError", "ModelError"])
def test_a_failed_staged_refit_gives_way_to_the_map_fit_once(tmp_path, monkeypatch, error):
    """A staged refit whose stage leaves the physical region, or whose start cannot hold a
    backlash's rotor at the model's timestep, falls back to the MAP fit from the model; under
    stated priors the same refit's MAP estimator runs alongside and would be that fallback bit for
    bit, so the staged one returns None and the pair's best is the MAP twin."""
    from identification.diagnosis import refit as rf
    from twin import errors

    exps, truth, _ = _lab(tmp_path, {"dry_friction": 5e-4}, seed=2)
    runs = [e for e in exps if e.kind == "free_swing"]
    data = rf.Data(tuple(e for e in runs if e.split == "train"), tuple(e for e in runs if e.split == "test"),
                   noise_floor(exps))  # fmt: skip

    def fails(*_a, **_k):
        raise getattr(errors, error)("the staged start is not physical")

    monkeypatch.setattr(rf, "staged_refit", fails)
    options = {"reference": truth, "max_nfev": 1, "nthread": 2}
    assert rf.refit(truth, data, estimator=rf.Estimator.STAGED, stated_priors=True, **options) is None
    twin = rf.refit(truth, data, estimator=rf.Estimator.MAP, stated_priors=True, **options)
    fallback = rf.refit(truth, data, estimator=rf.Estimator.STAGED, stated_priors=False, **options)
    assert "staged refit failed" in fallback.start and fallback.cost == twin.cost
    assert rf.best_of([None, twin]) is twin


def test_the_backward_step_replaces_a_general_effect_by_the_simpler_one_unless_the_test_prefers_it(monkeypatch):
    """simplified: a joint refit with static friction (which contains dry friction) on theta2 is
    refitted with dry friction in its place; the dry friction is kept when the static friction's LR
    over it is within the level (9.0), the static friction otherwise; a model without a general
    effect runs no refit."""
    import mujoco

    from identification.diagnosis import improve as im
    from twin.parameters import to_xml

    plain = load_spec()
    general = plain.copy()
    add_effect(general, "static_friction", 1e-3, joint="theta2")
    joint = replace(_refit(None, None, train=1.0), xml=to_xml(general), effects=(("static_friction", "theta2", 1e-3),))
    tasks = []

    def refits_of(train):
        def run(_executor, todo):
            tasks.extend(todo)
            return [replace(_refit("dry_friction", "theta2", train=train), xml=to_xml(plain)) for _ in todo]

        return run

    options = {"reference": plain, "priors": None, "max_nfev": 1, "executor": None, "stated_priors": False}
    monkeypatch.setattr(im, "run_refits", refits_of(1.0 + 8.0 / 20000))  # LR 8.0 of static over dry
    kept, replaced = im.simplified(joint, None, **options)
    assert replaced == (("static_friction", "dry_friction", "theta2"),) and kept.added.effect == "dry_friction"
    (task,) = tasks
    assert (task.added.effect, task.added.joint, task.size) == ("dry_friction", "theta2", 1e-3)
    assert effect_value(mujoco.MjSpec.from_string(task.xml), "static_friction", joint="theta2") == 0.0
    monkeypatch.setattr(im, "run_refits", refits_of(1.0 + 10.0 / 20000))  # LR 10.0: the static friction stays
    assert im.simplified(joint, None, **options) == (joint, ())
    tasks.clear()
    bare = replace(joint, xml=to_xml(plain), effects=(("dry_friction", "theta2", 1e-3),))
    assert im.simplified(bare, None, **options) == (bare, ()) and not tasks


def test_a_round_keeps_the_simpler_effect_the_backward_step_put_in_place_of_the_accepted_one():
    """Round.kept: the effect a round adds as its model keeps it, which names the round's file and
    the next round's effect list: the accepted static friction, or the dry friction that replaced
    it; no effect for a round that accepted none."""
    from identification.diagnosis.improve import Round
    from identification.diagnosis.search import Search

    def round_of(decision, simplified=()):
        search = Search(decision=decision, null=_refit(None, None, train=1.0), screens=(), refits=(),
                        current=_scores(1.0), floor={})  # fmt: skip
        return Round(1, search, joint=_refit(None, None, train=1.0), simplified=simplified)

    missing = Decision(Reason.EFFECT_MISSING, 40.0, 9.0, 5.0, 1.4, effect="static_friction", joint="theta2", size=1e-3)
    assert round_of(missing).kept == ("static_friction", "theta2")
    assert round_of(missing, (("static_friction", "dry_friction", "theta2"),)).kept == ("dry_friction", "theta2")
    assert round_of(missing, (("static_friction", "dry_friction", "theta1"),)).kept == ("static_friction", "theta2")
    off = Decision(Reason.PARAMETERS_OFF, 30.0, 25.0, 5.0, 1.4)
    assert round_of(off).kept is None


def test_a_round_reports_the_size_and_interval_of_the_joint_refit_it_wrote():
    """Round.decision: the test's reason and statistic, the accepted effect's size, 95 % interval
    and held-out residual those of the joint refit (the model written, which continues the
    candidate's budget-stopped refit); the search's own when the backward step replaced the
    accepted effect by a simpler one (the joint refit has no size of it)."""
    from dataclasses import replace

    from identification.diagnosis.improve import Round
    from identification.diagnosis.search import Search

    decision = Decision(Reason.EFFECT_MISSING, 40.0, 9.0, 5.0, 1.4, effect="backlash", joint="theta1", size=0.0277,
                        interval=(0.0276, 0.0278), after_mse=1.3, after_band=1.1)  # fmt: skip
    search = Search(decision=decision, null=_refit(None, None, train=1.0), screens=(), refits=(),
                    current=_scores(1.0), floor={})  # fmt: skip
    joint = replace(_refit(None, None, train=1.0, test=1.0), effects=(("backlash", "theta1", 0.0303),),
                    effect_stderr={"backlash@theta1": 1e-3})  # fmt: skip
    d = Round(1, search, joint=joint).decision
    assert (d.reason, d.effect, d.joint, d.statistic) == (Reason.EFFECT_MISSING, "backlash", "theta1", 40.0)
    assert d.size == 0.0303 and d.interval == pytest.approx((0.0303 - 1.96e-3, 0.0303 + 1.96e-3), rel=1e-3)
    assert d.after_mse == pytest.approx(1.0) and not d.above_floor_after
    simpler = Round(1, search, joint=joint, simplified=(("backlash", "dry_friction", "theta1"),))
    assert simpler.decision == decision


@pytest.mark.parametrize("estimator", ["staged", "map"])
def test_a_refit_is_scored_at_the_states_best_for_its_parameters(tmp_path, estimator):
    """The test compares profile likelihoods: a refit's train windows' states are the best for its
    parameters. A refit stopped after three iterations, its states re-fitted once more with the
    parameters held, gains less than LR 1 (an LR of 9 decides), and its residual is the one at the
    states it reports (the screen projects it on the refit's Jacobian)."""
    from identification.compare import simulate_experiments
    from identification.diagnosis.refit import Data, Estimator, polished, refit
    from identification.diagnosis.screen import data_residual
    from identification.fitting import fit
    from identification.rig_parameters import DEFAULT_PRIORS

    exps, _truth, model = _lab(tmp_path, {"dry_friction": 5e-4}, seed=2)
    runs = [e for e in exps if e.kind in ("free_swing", "step", "chirp")]
    data = Data(tuple(e for e in runs if e.split == "train"), tuple(e for e in runs if e.split == "test"),
                noise_floor(exps))  # fmt: skip
    r = refit(model, data, reference=load_spec(), max_nfev=3, keep_jacobian=True, held_out=False,
              estimator=Estimator(estimator))  # fmt: skip
    again = fit(r.spec, data.train, [], estimate_initial=True, estimate_initial_angles=True, initial=r.initial,
                weights=data.weights, max_nfev=5, uncertainties=False)  # fmt: skip
    assert lr_statistic(r.train, 0.0, score(data.train, again.predictions, data.floor), 0.0) < 1.0
    at_states = data_residual(data.train, simulate_experiments(r.spec, data.train, initial=r.initial), data.floor)
    assert r.residual is not None and r.jacobian is not None and r.jacobian.shape[0] == len(r.residual)
    assert np.allclose(r.residual[: len(at_states)], at_states, rtol=0, atol=1e-9 * np.abs(at_states).max())
    # a score test at a polished fit of the null's structure reads the same Jacobian, made from the refit alone
    again = polished(replace(r, jacobian=None, residual=None), data, reference=load_spec(), priors=DEFAULT_PRIORS,
                     max_nfev=2)  # fmt: skip
    assert again.cost <= r.cost and again.jacobian.shape == r.jacobian.shape
    at_states = data_residual(data.train, simulate_experiments(again.spec, data.train, initial=again.initial),
                              data.floor)  # fmt: skip
    assert np.allclose(again.residual[: len(at_states)], at_states, rtol=0, atol=1e-9 * np.abs(at_states).max())


def test_a_rounds_report_section_shows_the_joint_refits_size_and_says_the_table_is_the_candidates(tmp_path):
    """search_section with an improve round's decision: the verdict and the effect's card carry the
    joint refit's size, the refits' table the candidate's, and the text says which is which; a
    plain diagnosis (no decision given) shows its own and says nothing of a joint refit."""
    from identification.diagnose import search_section
    from identification.diagnosis.search import Search

    accepted = _refit("backlash", "theta1", train=1.0, value=0.0277, typical=(5e-3, 0.1))
    own = Decision(Reason.EFFECT_MISSING, 40.0, 9.0, 5.0, 1.4, effect="backlash", joint="theta1", size=0.0277,
                   interval=(0.0276, 0.0278))  # fmt: skip
    found = Search(decision=own, null=_refit(None, None, train=2.0), screens=(), refits=(accepted,),
                   current=_scores(2.0), floor={"theta1": 1e-3})  # fmt: skip
    joint = replace(own, size=0.0303, interval=(0.0302, 0.0305))
    section = search_section(found, tmp_path, decision=joint)
    assert "size 0.0303 rad" in section.verdict and section.cards[0].title.endswith("0.0303 rad")
    assert section.tables[0].rows[1][1] == "0.0277 rad"
    assert any("joint refit" in t for t in section.text)
    plain = search_section(found, tmp_path)
    assert "size 0.0277 rad" in plain.verdict and not any("joint refit" in t for t in plain.text)
    assert not any("from the priors" in t for t in plain.text)
    # a null that needed a parameter beyond its prior: the section says so, as the CLI's verdict does
    pulled = replace(found, decision=replace(own, implausible=(("inertia@link1", 8.4),)))
    assert any("inertia@link1 to +8.4 sd from the priors" in t for t in search_section(pulled, tmp_path).text)
