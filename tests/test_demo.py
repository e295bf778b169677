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
    for name in demo.HIDDEN:
        assert name in EFFECTS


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
