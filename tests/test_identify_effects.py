"""Staged identification with effects in the model: which stages fit which effect, and the real path
on short synthetic free swings with dry friction on theta2 (fast).

The swings hold theta1, so they show link 2's torques only relative to its inertia P2 (g2/P2,
b2/P2, F/P2): with P2 held at the model's value (the truth's P2 is 0.85x it, tests/test_identify's
plant) the fitted friction torque F is the truth's F/P2 times the model's P2.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from identification.identify_output import format_result, result_dict
from identification.stage_fit import effect_coordinates, exercised
from identification.staged import _first_seconds, _split_coordinates, identify
from tests.test_identify import synthetic_experiments, truth_spec
from twin.effects import add_effect, effect_value
from twin.model import load_spec
from twin.parameters import read_identifiable, read_parameters

F_TRUE = 8e-4  # N m, dry friction between the links in the synthetic plant


def test_stages_fit_the_effects_their_experiments_exercise():
    assert not exercised("dry_friction", "theta2", "step")  # link 2 held to link 1
    assert exercised("dry_friction", "theta2", "swing") and exercised("dry_friction", "theta2", "polish")
    assert not exercised("dry_friction", "theta1", "swing") and exercised("dry_friction", "theta1", "step")
    assert not exercised("delay", "motor", "swing") and exercised("delay", "motor", "step")
    assert not exercised("backlash", "theta1", "step") and exercised("backlash", "theta1", "free")
    spec = load_spec()
    assert effect_coordinates(spec, "polish") == []
    add_effect(spec, "dry_friction", 1e-3, joint="theta2")
    add_effect(spec, "backlash", 0.02, joint="theta1")
    names = {g: [p.name for p in effect_coordinates(spec, g)] for g in ("swing", "step", "free")}
    # link 2's effects are the swings': held in the unconstrained runs, refitted by the polish
    assert names == {"swing": ["dry_friction@theta2"], "step": [], "free": ["backlash@theta1"]}
    assert [p.name for p in effect_coordinates(spec, "polish")] == ["dry_friction@theta2", "backlash@theta1"]
    p = effect_coordinates(spec, "swing")[0]
    assert p.value == pytest.approx(1e-3) and p.lower > 0


def test_stage_coordinates_that_scale_link_2_carry_its_friction_along():
    """Stage 3 scales link 2 (P2, g2, b2 by k): the swings' friction F/P2 must stay what stage 1
    fitted, so F scales by k too; an effect on theta1 does not move."""
    spec = load_spec()
    add_effect(spec, "dry_friction", 1e-3, joint="theta2")
    add_effect(spec, "dry_friction", 2e-2, joint="theta1")
    q = read_identifiable(spec)
    p2 = next(c for c in _split_coordinates(q, read_parameters(spec)) if c.name == "P2")
    p2.apply(spec, 1.5 * q.P2)
    after = read_identifiable(spec)
    scaled = after.P2 / q.P2
    assert scaled == pytest.approx(1.5, rel=1e-9)
    assert after.g2 / after.P2 == pytest.approx(q.g2 / q.P2)
    assert effect_value(spec, "dry_friction", joint="theta2") / after.P2 == pytest.approx(1e-3 / q.P2, rel=1e-9)
    assert effect_value(spec, "dry_friction", joint="theta1") == pytest.approx(2e-2)


def test_first_seconds_keeps_the_start_of_a_run():
    tspec, _ = truth_spec()
    exps, _ = synthetic_experiments(tspec, scale=0.5, seed=5)
    e = exps[0]
    short = _first_seconds(e, 1.0)
    assert len(short.t) == round(1.0 / e.h) + 1 and short.t[-1] == pytest.approx(e.t[0] + 1.0)
    assert np.array_equal(short.y, e.y[: len(short.t)]) and short.name == e.name
    assert len(_first_seconds(e, 1e3).t) == len(e.t)


def test_free_swing_stage_recovers_dry_friction_relative_to_link_2_inertia():
    tspec, truth = truth_spec()
    add_effect(tspec, "dry_friction", F_TRUE, joint="theta2")
    exps, _ = synthetic_experiments(tspec, scale=0.5, seed=5)
    swings = [e for e in exps if e.kind == "free_swing"]
    spec = load_spec()
    add_effect(spec, "dry_friction", 2.5 * F_TRUE, joint="theta2")  # start well off
    p2_model = read_identifiable(spec).P2
    r = identify(spec, swings, groups=("swing",), quiet=True)  # no polish follows: the stage runs to convergence
    got = effect_value(r.spec, "dry_friction", joint="theta2")
    assert got / p2_model == pytest.approx(F_TRUE / truth.P2, rel=0.05)
    assert r.identifiable.g2 / r.identifiable.P2 == pytest.approx(truth.g2 / truth.P2, rel=0.01)
    (name, joint, value), = r.effects
    assert (name, joint, value) == ("dry_friction", "theta2", pytest.approx(got))
    lo, hi = r.effect_interval("dry_friction", "theta2")
    assert lo < got < hi
    d = result_dict(r)
    json.dumps(d)
    assert d["effects"][0]["effect"] == "dry_friction" and d["effects"][0]["interval95"][0] == pytest.approx(lo)
    assert "dry_friction@theta2" in format_result(r)


def test_the_polish_starts_from_the_given_model_when_the_stages_end_above_it():
    """identify's ``polish_start``: of the stages' end and the given model (with its runs' states)
    the polish starts from the one of lower cost on its runs. A refit of a fitted model then never
    starts its polish above that model, whatever its stages did (the nested alternative of the
    likelihood-ratio test)."""
    from identification.staged import _better_start, _start_cost

    tspec, _ = truth_spec()
    exps, _ = synthetic_experiments(tspec, seed=3, scale=0.5)
    runs = [e for e in exps if e.kind == "free_swing"][:3]
    states = {e.name: {"theta2": (float(e.y[0, 1]), 0.0)} for e in runs}
    off = tspec.copy()
    off.joint("theta2").damping = 5.0 * tspec.joint("theta2").damping
    assert _start_cost(off, runs, 1, states) > _start_cost(tspec, runs, 1, states)  # the test's premise
    spec, known, taken = _better_start(off, dict(states), (tspec, states), runs, 1)
    assert taken and spec.to_xml() == tspec.to_xml() and known == states
    spec, known, taken = _better_start(tspec, dict(states), (off, states), runs, 1)
    assert not taken and spec is tspec
    assert _better_start(off, dict(states), None, runs, 1)[2] is False
