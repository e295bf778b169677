"""The demo's HTML report: every model error named for what it is, full tables, headings that name
each place once, closed-loop plots, a page that fits a phone (fast: identification and the
candidate ranking stubbed with results made here, the rest real); and, with Chromium, its width."""

from __future__ import annotations

import importlib.util
import math
import re
from dataclasses import replace
from html.parser import HTMLParser
from pathlib import Path
from types import SimpleNamespace

import pytest

from identification import demo
from identification.report import (
    MEASURES,
    TEST_X0_FITTED,
    TRAIN_FROM_REST,
    Section,
    Table,
    render,
    write_report,
)

ROOT = Path(__file__).resolve().parent.parent


class _Page(HTMLParser):
    """Headings (h1-h3 text), tables (header, rows), images per h2 section, dt labels."""

    def __init__(self) -> None:
        super().__init__()
        self.headings: list[str] = []
        self.tables: list[tuple[list[str], list[list[str]]]] = []
        self.images: dict[str, int] = {}
        self.defined: list[str] = []
        self._text: list[str] | None = None
        self._row: list[str] | None = None
        self._section = ""

    def handle_starttag(self, tag, attrs):
        if tag in ("h1", "h2", "h3", "th", "td", "dt"):
            self._text = []
        elif tag == "table":
            self.tables.append(([], []))
        elif tag == "tr":
            self._row = []
        elif tag == "img":
            self.images[self._section] = self.images.get(self._section, 0) + 1

    def handle_data(self, data):
        if self._text is not None:
            self._text.append(data)

    def handle_endtag(self, tag):
        if tag in ("h1", "h2", "h3", "th", "td", "dt") and self._text is not None:
            text = "".join(self._text).strip()
            self._text = None
            if tag in ("h1", "h2", "h3"):
                self.headings.append(text)
                self._section = text if tag == "h2" else self._section
            elif tag == "dt":
                self.defined.append(text)
            elif tag == "th":
                self.tables[-1][0].append(text)
            else:
                self._row.append(text)
        elif tag == "tr" and self._row:
            self.tables[-1][1].append(self._row)
            self._row = None


def _png(path: Path) -> Path:
    from PIL import Image

    Image.new("RGB", (8, 8), "white").save(path)
    return path


def _ranking(missing_effect, current, best, spec):
    """A Ranking with a refitted effect (missing or not) and the parameters-only refit."""
    from identification.candidates import PARAMETERS_ONLY, Candidate, CandidateResult, Ranking, Scores
    from twin.effects import add_effect
    from twin.parameters import to_xml

    def scores(nrmse):
        return Scores(chi2=1.0, n=1000, mean_nrmse=nrmse, nrmse={}, typical=40.0 * nrmse)

    with_effect = spec.copy()
    add_effect(with_effect, "delay", 0.012, joint="motor")
    effect = CandidateResult(Candidate("delay", "motor", ("tau_e",)), 0.012, 0.001, {"tau_e": 0.011},
                             scores(best + 0.01), scores(best), 100.0, to_xml(with_effect))  # fmt: skip
    params = CandidateResult(Candidate(PARAMETERS_ONLY, "", ("tau_e",)), 0.0, math.nan, {"tau_e": 0.02},
                             scores(current), scores(current - 0.01), 200.0, to_xml(spec))  # fmt: skip
    verdict = f"Missing: delay@motor (test NRMSE {current:.4f} -> {best:.4f})." if missing_effect else (
        f"No missing effect: the residual is at the noise floor (test NRMSE {current:.4f}).")  # fmt: skip
    return Ranking(results=(effect, params), screens=(), current_test=scores(current),
                   floor={"theta1": 1e-3, "theta2": 1e-3}, verdict=verdict,
                   missing=effect if missing_effect else None)  # fmt: skip


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """The demo's report with identify stubbed (the twin as identified model), two diagnosis rounds
    whose rankings are made here (round 1 adds a motor delay, round 2 finds nothing) and the data
    plots replaced by a small PNG; the control traces and the ranking plot are real."""
    import identification.diagnose as diag
    import identification.staged as staged
    from identification import plots
    from twin.model import load_spec

    out = tmp_path_factory.mktemp("report") / "demo"
    mp = pytest.MonkeyPatch()
    real = diag.diagnose
    rounds = iter([(True, 0.1036, 0.0500), (False, 0.0500, 0.0500)])
    evidence = []  # the residual evidence of round 1, shown again in round 2 (it is not checked here)

    def fake(spec, experiments, **kw):
        missing, current, best = next(rounds)
        if not evidence:
            evidence.append(real(spec, experiments, candidates=False, progress=False))
        d = evidence[0]
        d = replace(d, comparison=replace(d.comparison, model=kw["model_name"]))
        return replace(d, ranking=_ranking(missing, current, best, spec))

    mp.setattr(staged, "identify", lambda spec, exps, **kw: SimpleNamespace(spec=load_spec()))
    for name in ("plot_comparison", "plot_before_after"):  # data plots not checked here: a small stand-in
        mp.setattr(plots, name, lambda *a, prefix, **kw: [_png(Path(a[-1]) / f"{prefix}.png")])
    for name in ("plot_residual_tests", "plot_decay", "plot_binned"):
        mp.setattr(plots, name, lambda data, path: _png(Path(path)))
    mp.setattr(diag, "diagnose", fake)
    try:
        r = demo.run_demo(out, seed=0)
    finally:
        mp.undo()
    text = r.report.read_text()
    parsed = _Page()
    parsed.feed(text)
    return SimpleNamespace(result=r, text=text, parsed=parsed)


def test_every_model_error_label_is_defined_on_the_page(page):
    labels = {h for header, _ in page.parsed.tables for h in header if "NRMSE" in h or "MSE" in h}
    assert len(labels) >= 4
    assert labels <= set(MEASURES), labels - set(MEASURES)
    assert labels <= set(page.parsed.defined)
    prose = re.sub(r"<dl.*?</dl>", "", page.text, flags=re.S)
    bare = re.findall(r"(?:test|train) NRMSE(?!, from rest|, x0 fitted)", prose)
    assert bare == []


def test_one_model_one_value_under_one_label(page):
    """Each (label, model file) pair has one value wherever the page shows it: the summary's row of
    a model and the ranking's 'model under test' row of the round that diagnosed it."""
    values: dict[tuple[str, str], list[str]] = {}
    for header, rows in page.parsed.tables:
        for row in rows:
            files = [c for c in row if re.fullmatch(r"[\w.-]+\.xml", c)]
            files += re.findall(r"model under test \(([\w.-]+\.xml)\)", row[0])
            for label, cell in zip(header, row, strict=True):
                if label in MEASURES and files:
                    values.setdefault((label, files[0]), []).append(cell)
    shown_twice = [k for k, v in values.items() if k[0] == TEST_X0_FITTED and len(v) >= 2]
    assert len(shown_twice) == 2  # fitted.xml (summary, round 1) and model_1_delay.xml (summary, round 2)
    assert all(len(set(v)) == 1 for v in values.values()), {k: v for k, v in values.items() if len(set(v)) > 1}
    (summary,) = [(h, rows) for h, rows in page.parsed.tables if "file" in h]
    header, rows = summary
    assert len(rows) == 2  # identified + delay
    train = [row[header.index(TRAIN_FROM_REST)] for row in rows]
    assert all(re.fullmatch(r"\d+\.\d{4}", c) for c in train), train


def test_headings_name_each_place_once(page):
    places = ("theta1", "theta2", "motor")
    headings = page.parsed.headings
    assert any("delay on actuator motor" in h for h in headings), headings
    for h in headings:
        words = re.findall(r"[a-z0-9_]+", h.lower())
        assert all(words.count(p) <= 1 for p in places), h


def test_the_page_fits_a_phone_and_shows_the_closed_loop(page):
    assert '<meta name="viewport" content="width=device-width, initial-scale=1">' in page.text
    assert re.search(r"img \{[^}]*max-width: 100%", page.text)
    assert page.text.count("<table>") == page.text.count('<div class="scroll"><table>') >= 3
    assert re.search(r"\.scroll \{[^}]*overflow-x: auto", page.text)
    assert "<script" not in page.text and "http://" not in page.text and "https://" not in page.text
    assert page.parsed.images.get("Control on the final twin", 0) == 2  # lqr and pid


def test_the_results_file_draws_the_error_by_round(page, tmp_path):
    script = _script()
    out = script.error_by_round(page.result.out / demo.RESULTS, tmp_path / "round.png")
    assert out.stat().st_size > 10_000


def _script():
    spec = importlib.util.spec_from_file_location("render_report", ROOT / "scripts" / "render_report.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.skipif(_script().chromium_path() is None, reason="chromium not installed")
def test_a_report_with_wide_content_does_not_scroll_sideways_at_390_px(tmp_path):
    """Measured by Chromium: a 60-column table and a 1600 px plot stay inside a 390 px frame; the
    same table written without the page's wrapper does not (the measurement sees overflow)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(16, 3))
    ax.plot([0, 1], [0, 1])
    fig.savefig(tmp_path / "wide.png", dpi=100)
    plt.close(fig)
    table = Table([f"column {k}" for k in range(60)], [[f"{k:.4f}" for k in range(60)]])
    good = write_report(tmp_path / "good.html", title="wide", sections=[
        Section("A wide table and a wide plot", text=["x" * 300], tables=[table], images=[tmp_path / "wide.png"])])  # fmt: skip
    bad = tmp_path / "bad.html"
    bad.write_text(render(title="wide", sections=[Section("t", tables=[table])]).replace('<div class="scroll">', ""))
    script = _script()
    chromium = script.chromium_path()
    scroll, client = script.page_width(chromium, good, 390)
    assert client == 390 and scroll <= client
    scroll, client = script.page_width(chromium, bad, 390)
    assert scroll > client
