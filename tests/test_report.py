"""The demo's HTML report: every model error named for what it is, full tables, headings that name
each place once, closed-loop plots, a page that fits a phone (fast: identification and the
improve rounds stubbed with results made here, the rest real); and, with Chromium, its width."""

from __future__ import annotations

import importlib.util
import math
import re
from html.parser import HTMLParser
from pathlib import Path
from types import SimpleNamespace

import pytest

from identification import demo
from identification.diagnosis.candidate import Candidate
from identification.diagnosis.improve import Improvement, Round
from identification.diagnosis.noise import Scores
from identification.diagnosis.refit import Refit
from identification.diagnosis.screen import Screen
from identification.diagnosis.search import Search
from identification.diagnosis.select import Decision, Reason
from identification.report import (
    MEASURES,
    MSE_NOISE,
    NRMSE_FROM_REST,
    TEST_FROM_REST,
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


def _scores(nrmse: float, mse: float) -> Scores:
    return Scores(chi2=mse * 20_000, n=20_000, tau=4.0, mean_nrmse=nrmse, nrmse={})


def _refit(spec, *, added=None, value=math.nan, train: Scores, test: Scores) -> Refit:
    """A refit of ``spec`` (its effects as they are) scored ``train``/``test``."""
    from twin.effects import effects_present
    from twin.parameters import to_xml

    return Refit(added=added, value=value, stderr=0.001 if added else math.nan,
                 effects=tuple((n, j, float(v)) for n, j, v in effects_present(spec)),
                 parameters={"gain@motor": 0.05}, prior_z={"gain@motor": 0.3}, ratio={"gain@motor": 1.0},
                 train=train, test=test, cost=train.chi2 + 0.09, xml=to_xml(spec))  # fmt: skip


def _rounds(spec, out: Path) -> Improvement:
    """The rounds of improve on ``spec`` (the identified model: the shipped one, identify being
    stubbed): round 1 accepts a motor delay of 12 ms (test NRMSE, x0 fitted 0.1036 -> 0.0500) and
    writes model_1_delay.xml into ``out``; round 2, on that model, decides it is at the noise floor."""
    from identification.diagnosis.select import critical, floor_band, statistic_of
    from twin.effects import add_effect
    from twin.parameters import save_model

    with_delay = spec.copy()
    add_effect(with_delay, "delay", 0.012, joint="motor")
    delay, friction = Candidate.on(spec, "delay", "motor"), Candidate.on(spec, "dry_friction", "theta2")
    current = _scores(0.1036, 9.0)
    null = _refit(spec, train=_scores(0.1000, 8.5), test=_scores(0.1000, 8.6))
    accepted = _refit(with_delay, added=delay, value=0.012, train=_scores(0.0510, 1.02), test=_scores(0.0510, 1.03))
    other = _refit(spec, added=friction, value=3e-4, train=_scores(0.0990, 8.4), test=_scores(0.0990, 8.5))
    decision = Decision(Reason.EFFECT_MISSING, statistic=statistic_of(accepted, null), threshold=critical(1),
                        mse=null.test.mse, floor_band=floor_band(null.test), effect="delay", joint="motor",
                        size=0.012, interval=(0.010, 0.014))  # fmt: skip
    first = Search(decision=decision, null=null, screens=(Screen(delay, 900.0, 225.0, 0.011),
                   Screen(friction, 40.0, 10.0, 3e-4)), refits=(accepted, other), current=current,
                   floor={"theta1": 1e-3, "theta2": 1e-3})  # fmt: skip
    joint = _refit(with_delay, train=_scores(0.0500, 1.01), test=_scores(0.0500, 1.02))
    model = save_model(with_delay, out / "model_1_delay.xml")
    again = _refit(with_delay, added=friction, value=1e-5, train=_scores(0.0500, 1.0099),
                   test=_scores(0.0500, 1.02))  # fmt: skip
    band = floor_band(joint.test)
    second = Search(decision=Decision(Reason.AT_NOISE_FLOOR, statistic=joint.test.mse, threshold=band,
                                      mse=joint.test.mse, floor_band=band),
                    null=joint, screens=(Screen(friction, 2.0, 0.5, 1e-5),), refits=(again,), current=joint.test,
                    floor=first.floor)  # fmt: skip
    return Improvement(rounds=(Round(1, first, joint, (), model), Round(2, second)), final=model)


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """The demo's report with identify stubbed (the twin as identified model), improve stubbed with
    the two rounds of :func:`_rounds` and the data plots replaced by a small PNG; the lab, the
    comparisons, the control traces and the score-test plot are real."""
    import identification.diagnosis.improve as improve_module
    import identification.staged as staged
    from identification import plots
    from twin.model import load_spec

    out = tmp_path_factory.mktemp("report") / "demo"
    mp = pytest.MonkeyPatch()
    made = []

    def improve(spec, experiments, *, out, **kw):
        made.append(_rounds(spec, out))
        return made[-1]

    mp.setattr(staged, "identify", lambda spec, exps, **kw: SimpleNamespace(spec=load_spec()))
    for name in ("plot_comparison", "plot_before_after"):  # data plots not checked here: a small stand-in
        mp.setattr(plots, name, lambda *a, prefix, **kw: [_png(Path(a[-1]) / f"{prefix}.png")])
    mp.setattr(improve_module, "improve", improve)
    try:
        r = demo.run_demo(out, seed=0)
    finally:
        mp.undo()
    assert len(made) == 1
    text = r.report.read_text()
    parsed = _Page()
    parsed.feed(text)
    return SimpleNamespace(result=r, text=text, parsed=parsed, improvement=made[0])


def test_every_model_error_label_is_defined_on_the_page(page):
    labels = {h for header, _ in page.parsed.tables for h in header if "NRMSE" in h or "MSE" in h}
    # the summary's three, the identified model's comparison, the score tables of the rounds
    assert len(labels) == 5
    assert labels == {TEST_FROM_REST, TRAIN_FROM_REST, TEST_X0_FITTED, NRMSE_FROM_REST, MSE_NOISE}
    assert labels <= set(MEASURES), labels - set(MEASURES)
    assert labels <= set(page.parsed.defined)
    prose = re.sub(r"<dl.*?</dl>", "", page.text, flags=re.S)
    bare = re.findall(r"(?:test|train) NRMSE(?!, from rest|, x0 fitted)", prose)
    assert bare == []


def _score_tables(page) -> list[list[list[str]]]:
    return [rows for header, rows in page.parsed.tables if MSE_NOISE in header]


def test_one_model_one_value_under_one_label(page):
    """Each (label, model file) pair has one value wherever the page shows it, the one the diagnosis
    measured: the identified model's test NRMSE, x0 fitted is round 1's model under test, the
    delay model's is its joint refit's, which is round 2's model under test and null refit."""
    first, second = page.improvement.rounds
    values: dict[tuple[str, str], list[str]] = {}
    for header, rows in page.parsed.tables:
        for row in rows:
            files = [c for c in row if re.fullmatch(r"[\w.-]+\.xml", c)]
            for label, cell in zip(header, row, strict=True):
                if label in MEASURES and files:
                    values.setdefault((label, files[0]), []).append(cell)
    fitted = {k[1]: v for k, v in values.items() if k[0] == TEST_X0_FITTED}
    assert len(fitted) == 2
    from identification.compare import held_out_nrmse
    from identification.dataset import load_dataset
    from twin.model import load_spec

    out = page.result.out
    exps = list(load_dataset(out / "data").experiments)
    assert fitted == {name: [f"{held_out_nrmse(load_spec(out / name), exps).nrmse:.4f}"]
                      for name in ("fitted.xml", "model_1_delay.xml")}  # fmt: skip
    assert all(len(set(v)) == 1 for v in values.values()), {k: v for k, v in values.items() if len(set(v)) > 1}
    tables = _score_tables(page)
    assert len(tables) == 2  # one per round
    assert [len(rows) for rows in tables] == [1 + len(first.search.refits), 1 + len(second.search.refits)]
    nulls = [rows[0] for rows in tables]
    assert [row[0] for row in nulls] == ["null: parameters only"] * 2
    assert nulls[1][-1] == f"{first.joint.test.mse:.2f}"  # the delay model, as round 2's null
    (summary,) = [(h, rows) for h, rows in page.parsed.tables if "file" in h]
    header, rows = summary
    assert len(rows) == 2  # identified + delay (round 2 writes no model)
    train = [row[header.index(TRAIN_FROM_REST)] for row in rows]
    assert all(re.fullmatch(r"\d+\.\d{4}", c) for c in train), train


def test_headings_name_each_place_once(page):
    places = ("theta1", "theta2", "motor")
    headings = page.parsed.headings
    assert [h for h in headings if h.startswith("Round ")] == [
        "Round 1: which physical effect is missing", "Round 1: adding delay on actuator motor",
        "Round 2: which physical effect is missing"]  # one search per round, one section per effect added
    for h in headings:
        words = re.findall(r"[a-z0-9_]+", h.lower())
        assert all(words.count(p) <= 1 for p in places), h


def test_the_page_fits_a_phone_and_shows_the_closed_loop(page):
    assert '<meta name="viewport" content="width=device-width, initial-scale=1">' in page.text
    assert re.search(r"img \{[^}]*max-width: 100%", page.text)
    # the summary, the identified model's comparison, a score table per round, the controllers
    assert page.text.count("<table>") == page.text.count('<div class="scroll"><table>') == 5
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
