"""rotpend demo: end to end on the built-in defaults (slow), and its command line (fast)."""

from __future__ import annotations

import argparse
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


def test_parameters_off_verdict_keeps_the_refitted_parameters(tmp_path, monkeypatch):
    """The demo's control flow when diagnose finds nothing missing but the parameters off: the
    parameters-only refit becomes the final twin (identify and diagnose stubbed, the rest real)."""
    from dataclasses import replace
    from types import SimpleNamespace

    import identification.diagnose as diag
    import identification.staged as staged
    from twin.model import load_spec
    from twin.parameters import read_identifiable, read_parameters, to_xml, write_parameters

    nominal = load_spec()
    off = nominal.copy()
    write_parameters(off, replace(read_parameters(off), b2=2 * read_parameters(off).b2))
    refit = SimpleNamespace(xml=to_xml(nominal), test=SimpleNamespace(mean_nrmse=0.05))
    ranking = SimpleNamespace(missing=None, result=lambda label: refit, current_test=SimpleNamespace(mean_nrmse=0.1))
    verdict = demo.PARAMETERS_OFF + " (stub)"
    monkeypatch.setattr(staged, "identify", lambda spec, exps, **kw: SimpleNamespace(spec=off))
    monkeypatch.setattr(diag, "diagnose", lambda *a, **kw: SimpleNamespace(ranking=ranking, verdict=verdict))
    monkeypatch.setattr(diag, "report_sections", lambda *a, **kw: [])
    r = demo.run_demo(tmp_path / "demo", seed=0, hidden={})
    (step,) = r.steps
    assert step.effect is None and step.model is not None and step.verdict == verdict
    assert r.final == step.model and r.final.is_file()
    assert read_identifiable(load_spec(r.final)).b2 == pytest.approx(read_identifiable(nominal).b2)
    assert "refitted parameters are kept" in demo.format_summary(r)
