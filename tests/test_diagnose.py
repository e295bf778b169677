"""diagnose on data with hidden effects: the missing effect is ranked first and its size recovered.

The fitting model is the virtual lab's true plant with the hidden effect removed (its parameters
exact), so what is tested is the diagnosis, not the identification (tests/test_demo.py runs the
whole path with staged identification). The default suite runs a reduced case (free swings only,
two candidates); the full matrix (every effect the lab can hide, seeds, sizes) is marked slow.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from identification.candidates import (
    PARAMETERS_ONLY,
    Candidate,
    candidates_for,
    evaluate_candidates,
    noise_floor,
    refit_candidate,
    score,
)
from identification.dataset import load_dataset
from identification.diagnose import as_dict, diagnose, report_sections, sparse_discrepancy, summary_lines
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


def test_reduced_case_finds_dry_friction_between_the_links(tmp_path):
    """Fast subset of the real path: free swings only, dry friction vs parameters-only refit."""
    exps, truth, model = _lab(tmp_path, {"dry_friction": 5e-4}, seed=1)
    swings = [e for e in exps if e.kind == "free_swing"][:6]
    train = [e for e in swings if e.split == "train"]
    test = [e for e in swings if e.split == "test"]
    assert train and test
    floor = noise_floor(swings)
    found = refit_candidate(
        model,
        Candidate("dry_friction", "theta2", ("b2",)),
        train,
        test,
        floor=floor,
        max_nfev=5,
        nthread=2,
        start_value=1e-3,
    )
    plain = refit_candidate(
        model, Candidate(PARAMETERS_ONLY, "", ("b2",)), train, test, floor=floor, max_nfev=6, nthread=2
    )
    true_value = effect_value(truth, "dry_friction", joint="theta2")
    assert found.value == pytest.approx(true_value, rel=0.15)
    assert found.test.chi2 < 0.2 * plain.test.chi2
    # each run starts from its noisy first reading and friction makes the swing end sensitive to it:
    # a few noise variances remain; the refit without the effect leaves many times more
    assert found.test.excess < 4.0
    assert plain.test.excess > 10 * found.test.excess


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
    assert d.ranking is None
    assert any(j == "theta2" for j, _ in d.flat)
    (band,) = [b for j, b in d.flat if j == "theta2"]
    assert band.lo == pytest.approx(0.47 * math.pi, abs=0.05)
    assert band.hi == pytest.approx(0.47 * math.pi + 0.35, abs=0.08)
    text = "\n".join(summary_lines(d))
    assert "flat readings" in text
    assert as_dict(d)["verdict"] == "candidates not evaluated"


# -- the full matrix (slow) ----------------------------------------------------------------------
LAB_EFFECTS = [
    ("dry_friction", "theta2", 5e-4),
    ("dry_friction", "theta2", 1.5e-3),
    ("dry_friction", "theta1", 0.05),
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


def _truth_test_scores(truth, exps, floor):
    """The true plant's test scores, each run from its estimated initial state like every candidate:
    the floor a model can reach on these runs. On a run that swings up over the top the sensor
    noise in the estimated initial state grows chaotically, so even the truth misses it (seed 12,
    backlash 0.03: the truth's test typical is 2.29 noise variances, sine_ramp_03 NRMSE 0.33)."""
    from identification.candidates import _open_loop, _predict

    test = [e for e in _open_loop(exps) if e.split == "test"]
    return score(test, _predict(truth, test, 2), floor)


def _affected_drop(ranking, result, truth_scores):
    """Ratio before/after of the mean test NRMSE over the signals the effect affects: those whose
    error before is more than twice the true plant's (the others are at the truth's floor already)."""
    before, after = [], []
    for key, nr in ranking.current_test.nrmse.items():
        if math.isfinite(nr) and nr > 2.0 * truth_scores.nrmse[key]:
            before.append(nr)
            after.append(result.test.nrmse[key])
    return float(np.mean(before)) / float(np.mean(after)) if before else math.inf


FLOOR_ALLOWANCE = 1.25
"""A refit is "at the noise floor" when its typical test MSE exceeds the true plant's by less than
this many noise variances: where the truth reaches 1 (no chaotic run), that is 2.25 sensor noise
variances, 1.5x the RMS of the noise."""


@pytest.mark.slow
@pytest.mark.parametrize(("effect", "joint", "size"), LAB_EFFECTS)
@pytest.mark.parametrize("seed", [11, 12])
def test_hidden_effect_is_ranked_first_and_recovered(tmp_path, effect, joint, size, seed):
    exps, truth, model = _lab(tmp_path, {effect: size}, seed=seed, joints={effect: joint})
    rk = evaluate_candidates(model, exps, refit_top=3, progress=False)
    assert rk.missing is not None, rk.verdict
    assert (rk.missing.candidate.effect, rk.missing.candidate.joint) == (effect, joint), rk.verdict
    true_value = effect_value(truth, effect, joint=joint)
    assert rk.missing.value == pytest.approx(true_value, rel=0.15)
    truth_scores = _truth_test_scores(truth, exps, rk.floor)
    drop = _affected_drop(rk, rk.missing, truth_scores)
    above_truth = rk.missing.test.typical - truth_scores.typical
    assert drop >= 5.0 or above_truth < FLOOR_ALLOWANCE, (drop, rk.missing.test.typical, truth_scores.typical)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [21, 22])
def test_clean_data_gives_no_missing_effect(tmp_path, seed):
    exps, _, model = _lab(tmp_path, {}, seed=seed)
    rk = evaluate_candidates(model, exps, refit_top=3, progress=False)
    assert rk.missing is None, rk.verdict
    assert rk.verdict.startswith("No missing effect")


@pytest.mark.slow
@pytest.mark.parametrize(
    ("first", "second"),
    [
        (("dry_friction", "theta2", 5e-4), ("backlash", "theta1", 0.03)),
        (("delay", "motor", 0.02), ("sensor_offset", "theta1", 0.03)),
    ],
    ids=["dry_friction+backlash", "delay+sensor_offset"],
)
def test_two_hidden_effects_are_found_one_after_the_other(tmp_path, first, second):
    effects = {first[0]: first[2], second[0]: second[2]}
    joints = {first[0]: first[1], second[0]: second[1]}
    exps, truth, model = _lab(tmp_path, effects, seed=31, joints=joints)
    found = []
    spec = model
    for _ in range(2):
        rk = evaluate_candidates(spec, exps, refit_top=3, progress=False)
        assert rk.missing is not None, rk.verdict
        found.append((rk.missing.candidate.effect, rk.missing.candidate.joint))
        import mujoco

        spec = mujoco.MjSpec.from_string(rk.missing.xml)
    assert set(found) == {(first[0], first[1]), (second[0], second[1])}
    for name, joint, _ in (first, second):
        assert effect_value(spec, name, joint=joint) == pytest.approx(
            effect_value(truth, name, joint=joint), rel=0.15
        )
    rk = evaluate_candidates(spec, exps, refit_top=2, progress=False)
    assert rk.missing is None, rk.verdict


def test_every_lab_effect_is_in_the_library():
    for effect, joint, _ in LAB_EFFECTS:
        assert effect in EFFECTS and joint in EFFECTS[effect].joints


def test_score_counts_noise_units():
    from identification.experiments import Experiment

    t = np.arange(0, 1, 0.005)
    rng = np.random.default_rng(0)
    y = np.column_stack([np.sin(t), np.cos(t)])
    e = Experiment(
        name="a", kind="other", t=t, u=np.zeros((len(t), 1)), y=y + 0.01 * rng.standard_normal(y.shape)
    )
    s = score([e], [y], {"theta1": 0.01, "theta2": 0.01})
    assert s.n == 2 * len(t)
    assert s.excess == pytest.approx(0.0, abs=0.2)
    assert s.typical == pytest.approx(s.chi2 / s.n, rel=0.05)  # one run, similar signals: the two agree


def test_typical_error_counts_each_run_once():
    """Ten runs: model A explains nine to the noise floor and misses a chaotic tenth by 30 noise
    sigmas; model B halves the tenth's error and misses every other by 3 sigmas. chi2 prefers B;
    the typical (geometric-mean) error prefers A, the model that explains more runs."""
    from identification.experiments import Experiment

    t = np.arange(0, 1, 0.005)
    rng = np.random.default_rng(1)
    sigma = 0.01
    runs, truth = [], []
    for k in range(10):
        y = np.column_stack([np.sin(t + k), np.cos(t + k)])
        truth.append(y)
        runs.append(Experiment(name=f"r{k}", kind="other", t=t, u=np.zeros((len(t), 1)),
                               y=y + sigma * rng.standard_normal(y.shape)))  # fmt: skip
    floor = {"theta1": sigma, "theta2": sigma}
    a = [y + (30 * sigma if k == 9 else 0.0) for k, y in enumerate(truth)]
    b = [y + (15 * sigma if k == 9 else 3 * sigma) for k, y in enumerate(truth)]
    sa, sb = score(runs, a, floor), score(runs, b, floor)
    assert sb.chi2 < sa.chi2
    assert sa.typical < sb.typical
    assert sa.typical == pytest.approx(901 ** 0.1, rel=0.1)  # nine runs at 1, one at 1 + 30^2


def _result(effect, *, train, test, value, n=1000):
    from identification.candidates import CandidateResult, Scores

    def scores(excess):
        return Scores(chi2=(1 + excess) * n, n=n, mean_nrmse=0.01, nrmse={}, typical=1 + excess)

    return CandidateResult(Candidate(effect, "theta2", ()), value, 0.0, {}, scores(train), scores(test), 0.0, "")


def test_the_simpler_of_two_nested_effects_wins_unless_the_general_fits_clearly_better():
    from identification.candidates import OCCAM, Scores, verdict

    current = Scores(chi2=601e3, n=1000, mean_nrmse=0.1, nrmse={}, typical=601.0)
    # LuGre better on test but worse on train -> plain Coulomb friction
    text, found = verdict([_result("static_friction", train=47.2, test=9.6, value=9.5e-4),
                           _result("dry_friction", train=38.4, test=25.6, value=5.1e-4)], current)  # fmt: skip
    assert found.candidate.effect == "dry_friction" and "preferred to static_friction" in text
    # better on train and on test by more than the margin -> the general effect
    clearly = 10.0 * (1 + OCCAM) + 1
    _, found = verdict([_result("static_friction", train=30.0, test=10.0, value=9.5e-4),
                        _result("dry_friction", train=38.4, test=clearly, value=5.1e-4)], current)  # fmt: skip
    assert found.candidate.effect == "static_friction"


def test_a_nested_pair_runs_off_unless_the_simpler_effect_fits_train_and_test_at_least_as_well():
    from identification.candidates import _runoff

    # Coulomb ahead on train and on test (typical MSE/noise): it alone is polished further
    dry = _result("dry_friction", train=1.75, test=4.0, value=5.1e-4)
    static = _result("static_friction", train=6.75, test=9.0, value=9.5e-4)
    assert _runoff((dry, static)) == (dry,) and _runoff((static, dry)) == (dry,)
    # LuGre ahead on either: only converged fits can tell them apart
    ahead_on_train = _result("static_friction", train=1.5, test=9.0, value=9.5e-4)
    assert _runoff((dry, ahead_on_train)) == (dry, ahead_on_train)
    ahead_on_test = _result("static_friction", train=6.75, test=3.0, value=9.5e-4)
    assert _runoff((ahead_on_test, dry)) == (ahead_on_test, dry)


def test_an_effect_refitted_to_a_negligible_size_is_not_reported():
    from identification.candidates import Scores, verdict

    current = Scores(chi2=16e3, n=1000, mean_nrmse=0.02, nrmse={}, typical=16.0)
    lo = EFFECTS["static_friction"].typical_range("theta2")[0]
    text, found = verdict([_result("static_friction", train=20.0, test=9.8, value=0.2 * lo)], current)
    assert found is None and text.startswith("No missing effect") and "negligible" in text


@pytest.mark.parametrize("start", ["twin", "table4"])
def test_start_combinations_count_the_rotor_once_in_a_model_with_a_gap(start):
    """Start values written into a model with backlash: its combinations with the gap closed are the
    start's (the rotor share of link 1's inertia counted once), the gap and other effects kept."""
    from dataclasses import replace

    from identification.candidates import start_combinations
    from identification.diagnose import start_spec
    from identification.fitting import IDENTIFIABLE
    from identification.staged import gap_closed
    from twin.parameters import read_identifiable, read_parameters, write_parameters

    spec = load_spec()
    params = read_parameters(spec)
    write_parameters(spec, replace(params, I1=1.3 * params.I1, b2=2 * params.b2))
    add_effect(spec, "backlash", 0.03)
    add_effect(spec, "dry_friction", 5e-4, joint="theta2")
    out = start_combinations(spec, start_spec(start, spec))
    want = read_identifiable(load_spec()).as_dict()
    got = read_identifiable(gap_closed(out)).as_dict()
    assert list(want) == list(got) == list(IDENTIFIABLE)
    for name, value in want.items():
        assert got[name] == pytest.approx(value, rel=1e-9), name
    assert effect_value(out, "backlash", joint="theta1") == pytest.approx(0.03)
    assert effect_value(out, "dry_friction", joint="theta2") == pytest.approx(5e-4)


def test_a_general_effect_is_refitted_with_the_simpler_one_it_contains():
    from identification.candidates import Screen, to_refit

    def sc(effect, joint, predicted):
        return Screen(Candidate(effect, joint, ()), 0.0, predicted, 0.0)

    screens = [sc("static_friction", "theta2", 10.0), sc("quadratic_drag", "theta2", 11.0),
               sc("dry_friction", "theta2", 12.0), sc("static_friction", "theta1", 13.0),
               sc("dry_friction", "theta1", 14.0), sc(PARAMETERS_ONLY, "", 15.0)]  # fmt: skip
    labels = [s.candidate.label for s in to_refit(screens, 2)]
    assert labels == ["static_friction@theta2", "quadratic_drag@theta2", "dry_friction@theta2", PARAMETERS_ONLY]
    labels = [s.candidate.label for s in to_refit(screens[2:], 2)]  # on its own joint only
    assert labels == ["dry_friction@theta2", "static_friction@theta1", "dry_friction@theta1", PARAMETERS_ONLY]
    labels = [s.candidate.label for s in to_refit([screens[0], screens[2], screens[5]], 2)]  # already in
    assert labels == ["static_friction@theta2", "dry_friction@theta2", PARAMETERS_ONLY]


def test_an_effect_nested_with_one_present_is_not_a_candidate():
    spec = load_spec()
    add_effect(spec, "static_friction", 1e-3, joint="theta2")
    labels = {c.label for c in candidates_for(spec)}
    assert "dry_friction@theta2" not in labels and "static_friction@theta2" not in labels
    assert "dry_friction@theta1" in labels and "static_friction@theta1" in labels


def test_the_refit_from_the_start_that_fits_train_better_is_kept():
    from dataclasses import replace

    from identification.candidates import STARTS, keep_better
    from twin.errors import ParameterError

    staged = replace(_result("dry_friction", train=9.6, test=5.0, value=5e-4), seconds=40.0, start=STARTS[0])
    polish = replace(_result("dry_friction", train=65.9, test=2.0, value=6e-4), seconds=25.0, start=STARTS[1])
    kept = keep_better([polish, staged])
    assert kept.value == 5e-4 and kept.seconds == 65.0  # train decides, not the test score
    assert kept.message.startswith(f"kept the {STARTS[0]}")
    alone = keep_better(["polish from the model under test failed (g1 < 0)", staged])
    assert "failed" in alone.message and alone.value == 5e-4
    with pytest.raises(ParameterError):
        keep_better(["staged failed", "polish failed"])


def test_screens_too_close_to_tell_apart_are_refitted_too(tmp_path):
    """Free swings with dry friction hidden on theta2, each candidate screened with its own
    interacting parameters: dry friction and quadratic drag (two dissipations on theta2, each with a
    b2 step) both remove almost all of the error, so the one-step screen cannot tell them apart and
    both are refitted; armature and the sensor effects gain a small share and are not."""
    from identification.candidates import CLOSE_GAIN, EXTRA_REFITS, screen_candidates, to_refit

    exps, _, model = _lab(tmp_path, {"dry_friction": 5e-4}, seed=1)
    swings = [e for e in exps if e.kind == "free_swing"][:6]
    train = [e for e in swings if e.split == "train"]
    labels = ("dry_friction@theta2", "quadratic_drag@theta2", "armature@theta2", "sensor_offset@theta2",
              "sensor_deadzone@theta2", PARAMETERS_ONLY)  # fmt: skip
    cands = [c for c in candidates_for(model) if c.label in labels]
    screens = screen_candidates(model, cands, train, floor=noise_floor(swings))
    assert sorted(s.candidate.label for s in screens) == sorted(labels)
    effects = [s for s in screens if s.candidate.effect != PARAMETERS_ONLY]
    best = effects[0]
    assert best.candidate.label == "dry_friction@theta2" and best.predicted < 0.01 * best.current
    close = {s.candidate.label for s in effects[1:] if s.gain >= CLOSE_GAIN * best.gain}
    assert close == {"quadratic_drag@theta2"} and len(close) <= EXTRA_REFITS
    assert [s.candidate.label for s in to_refit(screens, 1)] == [
        "dry_friction@theta2", "quadratic_drag@theta2", PARAMETERS_ONLY]  # fmt: skip
    # asked for the top two, the close one is among them and nothing far is added
    assert [s.candidate.label for s in to_refit(screens, 2)] == [
        "dry_friction@theta2", "quadratic_drag@theta2", PARAMETERS_ONLY]  # fmt: skip


def test_when_every_screen_moves_the_same_parameters_gains_count_from_their_own_step(tmp_path):
    """Free swings with dry friction hidden on theta2, screened from a model whose b2 is 3x off: the
    parameters' own step (every combination but the reference, as a full refit moves them) removes
    most of the error, so what an effect gains beyond it tells the effects apart. Counted from the
    current model every gain holds that shared step and the screen cannot separate them."""
    from dataclasses import replace as dc_replace

    from identification.candidates import CLOSE_GAIN, EXTRA_REFITS, REFERENCE, screen_candidates, to_refit
    from identification.fitting import IDENTIFIABLE
    from twin.parameters import read_parameters, write_parameters

    exps, _, model = _lab(tmp_path, {"dry_friction": 1.5e-3}, seed=1)
    params = read_parameters(model)
    write_parameters(model, dc_replace(params, b2=3.0 * params.b2))
    swings = [e for e in exps if e.kind == "free_swing"][:6]
    train = [e for e in swings if e.split == "train"]
    labels = ("dry_friction@theta2", "quadratic_drag@theta2", "armature@theta2", "sensor_offset@theta2",
              PARAMETERS_ONLY)  # fmt: skip
    cands = [c for c in candidates_for(model) if c.label in labels]
    assert sorted(c.label for c in cands) == sorted(labels)
    every = tuple(p for p in IDENTIFIABLE if p != REFERENCE)
    screens = screen_candidates(model, cands, train, floor=noise_floor(swings), parameters=every)
    assert sorted(s.candidate.label for s in screens) == sorted(labels)
    (own,) = [s for s in screens if s.candidate.effect == PARAMETERS_ONLY]
    assert all(s.baseline == own.predicted and s.current == own.current for s in screens)
    assert own.predicted < 0.1 * own.current  # the premise: the step fixes most of the 3x b2 error
    assert own.gain == 0.0
    effects = [s for s in screens if s.candidate.effect != PARAMETERS_ONLY]
    best, rest = effects[0], effects[1:]
    assert best.candidate.label == "dry_friction@theta2" and best.gain > 0
    assert all(s.gain < CLOSE_GAIN * best.gain for s in rest)  # beyond the shared step it stands alone
    assert [s.candidate.label for s in to_refit(screens, 1)] == ["dry_friction@theta2", PARAMETERS_ONLY]
    # the same predictions with gains counted from the current model: each holds the parameters' step,
    # every one is within CLOSE_GAIN of the best, and the next EXTRA_REFITS are refitted as well
    narrow = [dc_replace(s, baseline=math.nan) for s in screens]
    from_current = [s.gain for s in narrow if s.candidate.effect != PARAMETERS_ONLY]
    assert from_current[0] == max(from_current) and min(from_current) >= CLOSE_GAIN * from_current[0]
    chosen = [s.candidate.label for s in to_refit(narrow, 1)]
    assert chosen == [s.candidate.label for s in effects[: 1 + EXTRA_REFITS]] + [PARAMETERS_ONLY]


def test_the_pool_refits_each_candidate_from_both_starts(tmp_path):
    """evaluate_candidates' process pool on the free swings: a task per (candidate, start), put back
    together per candidate; dry friction found at its size, parameters-only refitted the same way."""
    from identification.candidates import STARTS

    exps, truth, model = _lab(tmp_path, {"dry_friction": 5e-4}, seed=1)
    swings = [e for e in exps if e.kind == "free_swing"][:6]
    cands = [Candidate("dry_friction", "theta2", ("b2",)), Candidate(PARAMETERS_ONLY, "", ("b2",))]
    rk = evaluate_candidates(model, swings, candidates=cands, max_nfev=2, polish=1, start=load_spec(),
                             workers=2, progress=False)  # fmt: skip
    assert sorted(r.label for r in rk.results) == sorted(c.label for c in cands)
    assert all(r.start in STARTS and "against" in r.message for r in rk.results)  # both starts ran
    assert rk.missing is not None and rk.missing.label == "dry_friction@theta2"
    assert rk.missing.value == pytest.approx(effect_value(truth, "dry_friction", joint="theta2"), rel=0.15)


def test_the_next_round_reuses_the_staged_refit_that_made_its_model(tmp_path, monkeypatch):
    """Round 1 refits dry friction from both starts and keeps each candidate's staged refit; round 2
    on the model that refit made gets it as its parameters-only staged refit (the same stages on
    the same parameters) and runs only the polish from the model under test."""
    import mujoco

    import identification.candidates as candidates
    from identification.candidates import STARTS

    exps, _, model = _lab(tmp_path, {"dry_friction": 5e-4}, seed=1)
    swings = [e for e in exps if e.kind == "free_swing"][:6]
    cands = [Candidate("dry_friction", "theta2", ("b2",)), Candidate(PARAMETERS_ONLY, "", ("b2",))]
    first = evaluate_candidates(model, swings, candidates=cands, max_nfev=2, polish=1, start=load_spec(),
                                workers=1, progress=False)  # fmt: skip
    assert set(first.staged) == {"dry_friction@theta2", PARAMETERS_ONLY}
    assert all(r.start == STARTS[0] for r in first.staged.values())
    made = first.staged["dry_friction@theta2"]
    ran = []
    worker = candidates._worker

    def counted(args, nthread=1):
        ran.append((args[1].label, args[-1]))
        return worker(args, nthread=nthread)

    monkeypatch.setattr(candidates, "_worker", counted)
    found = mujoco.MjSpec.from_string(first.result("dry_friction@theta2").xml)
    second = evaluate_candidates(found, swings, candidates=[Candidate(PARAMETERS_ONLY, "", ("b2",))], max_nfev=2,
                                 polish=1, start=load_spec(), workers=1, progress=False, refit_at_floor=True,
                                 staged_parameters_only=made)  # fmt: skip
    assert ran == [(PARAMETERS_ONLY, (STARTS[1],))]  # the polish only
    params = second.result(PARAMETERS_ONLY)
    kept_staged = params.start == STARTS[0]
    assert (params.train.typical == made.train.typical) == kept_staged
    assert params.train.typical <= made.train.typical and params.value == 0.0
    assert "reused" in params.message


def test_a_screen_moving_every_refitted_combination_sees_an_effect_the_model_absorbed(tmp_path):
    """Seed 31 with a 20 ms motor delay and a theta1 sensor offset hidden, and a model under test
    that has the offset and combinations that took up the delay (rotor inertia P1 7x, tau_e
    12.3 ms: what a refit with the offset and without the delay reaches on these runs). Screened
    with only its interacting parameters (tau_e, km) the delay gains little, since the bias sits in
    P1; with every combination a full refit moves in each screen step, the step can undo the bias
    and the delay screens first, leaving half the runner-up's error or less."""
    from dataclasses import replace as dc_replace

    from identification.candidates import REFERENCE, _open_loop, screen_candidates
    from identification.fitting import IDENTIFIABLE, write_identifiable
    from twin.parameters import read_identifiable, read_parameters

    effects, joints = {"delay": 0.02, "sensor_offset": 0.03}, {"delay": "motor", "sensor_offset": "theta1"}
    exps, _, model = _lab(tmp_path, effects, seed=31, joints=joints)
    add_effect(model, "sensor_offset", 0.02996, joint="theta1")
    round1 = dict(P1=0.08025, P2=4.737e-4, P3=5.561e-4, g1=0.09531, g2=0.05496, b1=5.410, b2=4.257e-5, tau_e=0.01227)
    write_identifiable(model, dc_replace(read_identifiable(model), **round1), read_parameters(model))
    train = [e for e in _open_loop(exps) if e.split == "train"]
    floor = noise_floor(exps)
    cands = [c for c in candidates_for(model) if c.label in
             ("delay@motor", "armature@theta1", "armature@theta2", "quadratic_drag@theta1", "dry_friction@theta2",
              PARAMETERS_ONLY)]  # fmt: skip
    every = tuple(p for p in IDENTIFIABLE if p != REFERENCE)
    narrow = screen_candidates(model, cands, train, floor=floor)
    wide = screen_candidates(model, cands, train, floor=floor, parameters=every)
    delay = {sc.candidate.label: sc for sc in narrow}["delay@motor"]
    assert wide[0].candidate.label == "delay@motor"
    assert wide[0].predicted < 0.25 * delay.predicted
    assert wide[0].predicted < 0.5 * wide[1].predicted  # it leaves half the runner-up's error, or less


def test_a_model_at_the_noise_floor_is_neither_screened_nor_refitted(tmp_path):
    """The true plant on clean free swings is at the noise floor, and that verdict does not depend
    on the screen or the refits (identification.candidates.verdict checks the model under test
    first): no candidate is screened or refitted, unless asked; asked, the verdict is the same."""
    exps, _, model = _lab(tmp_path, {}, seed=1)
    swings = [e for e in exps if e.kind == "free_swing"][:6]
    cands = [Candidate("dry_friction", "theta2", ("b2",)), Candidate(PARAMETERS_ONLY, "", ("b2",))]
    kw = dict(candidates=cands, max_nfev=1, polish=1, start=load_spec(), workers=1, progress=False)
    rk = evaluate_candidates(model, swings, **kw)
    assert rk.current_test.excess < 2.0  # the premise: the truth is at the floor (MIN_EXCESS)
    assert rk.results == () and rk.screens == () and "noise floor" in rk.not_refitted
    assert rk.missing is None and rk.verdict.startswith("No missing effect: the residual is at the noise floor")
    asked = evaluate_candidates(model, swings, refit_at_floor=True, **kw)
    assert len(asked.results) == 2 and len(asked.screens) == 2 and asked.not_refitted == ""
    assert asked.verdict == rk.verdict
    d = diagnose(model, swings, progress=False)  # the whole library: nothing screened or refitted
    assert d.ranking is not None and d.ranking.results == () and d.ranking.screens == ()
    text = "\n".join(summary_lines(d))
    assert "none screened or refitted" in text and "--refit-at-floor" in text
    assert as_dict(d)["ranking"]["not_refitted"] == d.ranking.not_refitted
    (section,) = [s for s in report_sections(d, tmp_path) if s.heading == "Which physical effect is missing"]
    assert section.images == [] and any("None was screened or refitted" in t for t in section.text)
    assert not any("Every candidate was screened" in t for t in section.text)


def test_when_no_chosen_candidate_explains_the_error_the_others_are_refitted(tmp_path):
    """The screen is one linearized step and can rank the missing effect low (from a model that
    absorbed it in its other parameters, a probe of the true size can fit worse than none). Made to choose no effect here (refit_top=0: the parameters only), the refits explain
    nothing, so before its verdict the ranking refits the candidates it had screened out and finds
    the hidden dry friction; without widening it says no candidate was tried."""
    exps, truth, model = _lab(tmp_path, {"dry_friction": 1.5e-3}, seed=1)
    swings = [e for e in exps if e.kind == "free_swing"][:6]
    cands = [Candidate("armature", "theta2", ("P3",)), Candidate("dry_friction", "theta2", ("b2",)),
             Candidate(PARAMETERS_ONLY, "", ("b2",))]  # fmt: skip
    kw = dict(candidates=cands, refit_top=0, max_nfev=2, polish=1, start=load_spec(), workers=1, progress=False)
    narrow = evaluate_candidates(model, swings, widen=False, **kw)
    assert narrow.current_test.excess > 10  # the premise: dry friction this size is far above the floor
    assert [r.label for r in narrow.results] == [PARAMETERS_ONLY] and narrow.widened == 0
    assert narrow.missing is None
    rk = evaluate_candidates(model, swings, **kw)
    assert rk.widened == 2 and len(rk.results) == 3
    assert rk.missing is not None and rk.missing.label == "dry_friction@theta2", rk.verdict
    assert rk.missing.value == pytest.approx(effect_value(truth, "dry_friction", joint="theta2"), rel=0.15)


def test_a_widened_verdict_must_beat_the_negligible_refits_too():
    """A widened ranking with no effect missing: armature on theta1 beats the parameters-only refit
    (test typical 4.23 against 7.0, from 7.6), but a theta2 offset refitted to a negligible size, a
    parameters-only refit along another path, reaches 3.42. Judged against the parameters-only
    refit alone it is a missing effect; judged against the negligible refits too, as a widened
    ranking is, it is not."""
    from identification.candidates import CandidateResult, Scores, verdict

    def scores(typical: float) -> Scores:
        return Scores(chi2=1.0, n=1000, mean_nrmse=0.05, nrmse={}, rss=1.0, typical=typical)

    def result(effect: str, joint: str, value: float, test_typical: float) -> CandidateResult:
        return CandidateResult(candidate=Candidate(effect, joint, ()), value=value, stderr=math.nan, parameters={},
                               train=scores(test_typical), test=scores(test_typical), bic=0.0, xml="", seconds=0.0,
                               message="")  # fmt: skip

    results = [result("armature", "theta1", 2.89e-3, 4.23), result("sensor_offset", "theta2", -1.4e-4, 3.42),
               result(PARAMETERS_ONLY, "", 0.0, 7.0)]  # fmt: skip
    current = scores(7.6)
    _, missing = verdict(results, current)
    assert missing is not None and missing.candidate.effect == "armature"  # the parameters-only refit alone
    text, missing = verdict(results, current, negligible_as_parameters=True)
    assert missing is None and text.startswith("No missing effect"), text
