"""rotpend demo: end to end on the built-in defaults (slow), and its command line (fast)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import pytest

from identification import demo
from twin.effects import EFFECTS


def test_arguments_and_defaults():
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    args = parser.parse_args([])
    assert args.out == Path("rotpend-demo") and args.seed == 0
    assert "./rotpend-demo" in parser.format_help()
    assert set(demo.HIDDEN) == {"dry_friction", "backlash"}  # the seed's suspects
    for name in demo.HIDDEN:
        assert name in EFFECTS


def test_an_out_that_is_a_file_is_refused_before_any_work(tmp_path, capsys):
    from twin import cli

    out = tmp_path / "taken"
    out.write_text("keep me")
    assert cli.main(["demo", "--out", str(out)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and "not a folder" in err[0]
    assert out.read_text() == "keep me"


@pytest.mark.slow
def test_demo_finds_both_suspects_and_the_error_falls(tmp_path):
    r = demo.run_demo(tmp_path / "demo", seed=0)
    found = [(s.effect, s.joint) for s in r.steps if s.effect]
    assert set(found) == {("dry_friction", "theta2"), ("backlash", "theta1")}, [s.verdict for s in r.steps]
    for s in r.steps:
        if s.effect:
            assert s.after < s.before
    assert r.steps[-1].effect is None and r.steps[-1].verdict.startswith("No missing effect")
    first, last = r.steps[0].before, [s for s in r.steps if s.effect][-1].after
    assert first > 5 * last
    sizes = {n: v for n, _, v in r.found}
    relative = {n: (mine, true) for n, _, _, mine, true in r.relative}
    assert r.hidden == demo.HIDDEN
    for name, hidden in r.hidden.items():
        if name in relative:  # a torque: angle data fix it relative to its combination (km is a prior)
            mine, true = relative[name]
            assert mine == pytest.approx(true, rel=0.15), (name, relative)
        else:
            assert sizes[name] == pytest.approx(hidden, rel=0.15), (name, sizes)
    summary = demo.format_summary(r)
    assert "hidden" in summary and all(name in summary for name in r.hidden)
    text = r.report.read_text()
    assert "data:image/png;base64," in text and "https://" not in text
    for name in ("lqr.mcap", "pid.mcap", "fitted.xml"):
        assert (r.out / name).is_file()
    assert r.final.is_file()
    assert "report:" in demo.format_summary(r)


def _stub_search(spec, reason):
    """A search of ``spec`` that accepts nothing: the null refit is ``spec`` itself, no candidate."""
    from identification.diagnosis.noise import Scores
    from identification.diagnosis.refit import Refit
    from identification.diagnosis.search import Search
    from identification.diagnosis.select import Decision
    from twin.parameters import to_xml

    scores = Scores(chi2=2.0e4, n=10_000, tau=3.0, mean_nrmse=0.05, nrmse={})
    null = Refit(added=None, value=math.nan, stderr=math.nan, effects=(), parameters={}, prior_z={}, ratio={},
                 train=scores, test=scores, cost=scores.chi2, xml=to_xml(spec))  # fmt: skip
    decision = Decision(reason, statistic=40.0, threshold=30.0, mse=scores.mse, floor_band=1.05)
    return Search(decision=decision, null=null, screens=(), refits=(), current=scores, floor={"theta1": 1e-3})


def test_a_round_without_an_accepted_effect_keeps_the_identified_model(tmp_path, monkeypatch):
    """The demo's control flow when the diagnosis accepts no effect (here: parameters off): no
    model is written, the identified model is the final twin as identified (not the null refit,
    which has the shipped link-2 damping), and the summary says the decision (identify and improve
    stubbed, the rest real)."""
    from dataclasses import replace
    from types import SimpleNamespace

    import identification.diagnosis.improve as improve_module
    import identification.staged as staged
    from identification.diagnosis.improve import Improvement, Round
    from identification.diagnosis.select import Reason
    from identification.diagnosis.text import describe
    from twin.model import load_spec
    from twin.parameters import read_identifiable, read_parameters, write_parameters

    off = load_spec()
    write_parameters(off, replace(read_parameters(off), b2=2 * read_parameters(off).b2))
    calls = []

    def improve(spec, experiments, *, out, **kw):
        calls.append(out)
        return Improvement(rounds=(Round(1, _stub_search(load_spec(), Reason.PARAMETERS_OFF)),), final=None)

    monkeypatch.setattr(staged, "identify", lambda spec, exps, **kw: SimpleNamespace(spec=off))
    monkeypatch.setattr(improve_module, "improve", improve)
    r = demo.run_demo(tmp_path / "demo", seed=0, hidden={})
    assert calls == [r.out]
    decision = describe(_stub_search(load_spec(), Reason.PARAMETERS_OFF).decision)
    (step,) = r.steps
    assert step.effect is None and step.model is None and step.verdict == decision
    assert step.after == step.before  # the model under test is kept: its error is unchanged
    assert r.final == r.fitted and r.found == ()
    assert read_identifiable(load_spec(r.final)).b2 == pytest.approx(read_identifiable(off).b2)
    summary = demo.format_summary(r)
    assert f"then: {decision}" in summary and "refitted parameters are kept" not in summary
