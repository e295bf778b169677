"""One self-contained HTML page: tables, plots (PNG as base64 data URIs), cards; inline CSS, no network.

A page is a list of :class:`Section` s; :func:`write_report` renders and writes it atomically
(temporary file + rename), so a failed run never leaves half a report behind. The page fits a
phone's width: images scale down, wide tables scroll inside their own box.

Model errors are named by what they measure (:data:`MEASURES`): a whole run simulated from rest
at its first reading (what ``rotpend compare --initial rest`` prints) scores differently from the
same run simulated from an initial state fitted to it (what the diagnosis ranks by), so the two
never share a label; the page defines each label it uses.
"""

from __future__ import annotations

import base64
import html
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from twin.files import atomic_write

_CSS = """
html { -webkit-text-size-adjust: 100%; }
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 1100px; color: #222; line-height: 1.45; padding: 0 1em; }
h1 { font-size: 1.6em; border-bottom: 2px solid #3465a4; padding-bottom: .2em; }
h2 { font-size: 1.25em; margin-top: 2em; color: #204a87; }
h3 { font-size: 1.05em; }
table { border-collapse: collapse; margin: .8em 0; font-size: .9em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: right; }
th { background: #eef2f8; }
td:first-child, th:first-child { text-align: left; }
caption { caption-side: top; text-align: left; font-style: italic; padding-bottom: .3em; }
img { max-width: 100%; height: auto; border: 1px solid #ddd; margin: .5em 0; box-sizing: border-box; }
.scroll { overflow-x: auto; max-width: 100%; }
p, h1, h2, h3, li, dd, figcaption, .verdict { overflow-wrap: anywhere; }
dt { font-weight: bold; margin-top: .4em; }
dd { margin-left: 1.5em; }
figure { margin: 1em 0; }
figcaption { font-size: .85em; color: #555; }
.card { border: 1px solid #bbb; border-left: 5px solid #3465a4; padding: .5em 1em; margin: .8em 0;
        background: #fafbfd; }
.card.best { border-left-color: #4e9a06; }
.verdict { font-size: 1.1em; padding: .6em 1em; background: #fff7e0; border: 1px solid #e0c060; }
.muted { color: #666; font-size: .85em; }
"""


TEST_FROM_REST = "test NRMSE, from rest"
TRAIN_FROM_REST = "train NRMSE, from rest"
TEST_X0_FITTED = "test NRMSE, x0 fitted"
TRAIN_X0_FITTED = "train NRMSE, x0 fitted"
NRMSE_FROM_REST = "NRMSE, from rest"
NRMSE_X0_ESTIMATED = "NRMSE, x0 estimated"
NRMSE_X0_GIVEN = "NRMSE, x0 given"
MSE_NOISE = "test MSE/noise"

_ONE_SIGNAL = (
    "one signal of one run: ||y - y_hat|| / ||y - mean(y)|| (0 is perfect; fit% = 100 (1 - NRMSE), as MATLAB "
    "compare prints it), "
)
_FROM_REST = (
    "each run simulated over its whole length from rest at its first reading, open-loop runs replaying "
    "their recorded command and closed-loop runs with their controller in the loop (rotpend compare "
    "--initial rest)"
)
_X0_FITTED = (
    "each open-loop run simulated from initial angles and velocities fitted to that run (the model's "
    "parameters held), as the diagnosis scores the model under test and every "
    "refitted candidate; closed-loop runs are left out"
)
MEASURES: dict[str, str] = {
    NRMSE_FROM_REST: _ONE_SIGNAL + _FROM_REST + ".",
    NRMSE_X0_ESTIMATED: _ONE_SIGNAL + "each open-loop run simulated from initial "
    "angles and velocities fitted to that run (the model's parameters held) and "
    "closed-loop runs from rest with their controller in the loop (rotpend compare, its default).",
    NRMSE_X0_GIVEN: _ONE_SIGNAL + "each run simulated from the initial state its caller gave.",
    TEST_FROM_REST: "mean NRMSE over the signals of the test runs, " + _FROM_REST + ".",
    TRAIN_FROM_REST: "mean NRMSE over the signals of the train runs, " + _FROM_REST + ".",
    TEST_X0_FITTED: "mean NRMSE over the signals of the test runs, " + _X0_FITTED + ".",
    TRAIN_X0_FITTED: "mean NRMSE over the signals of the train runs, " + _X0_FITTED + ".",
    MSE_NOISE: "the mean squared residual of the test runs in units of the sensor noise variance (every "
    "sample of every test signal, " + _X0_FITTED + "; a chaotic or undriven run cut into multiple-shooting windows, each "
    "from its own fitted state; 1 = at the noise floor).",
}
"""Every model-error label the pages use, with what it measures."""


def nrmse_label(initial: str) -> str:
    """The per-signal NRMSE label of a Comparison started as ``initial`` (rest / estimate / given)."""
    return {"rest": NRMSE_FROM_REST, "estimate": NRMSE_X0_ESTIMATED}.get(initial, NRMSE_X0_GIVEN)


def effect_place(effect: str, joint: str) -> str:
    """'delay on actuator motor', 'backlash on joint theta1': an effect and where it sits, each named once."""
    from twin.effects import EFFECTS

    target = EFFECTS[effect].target if effect in EFFECTS else "joint"
    return f"{effect} on {target} {joint}" if joint else effect


@dataclass(frozen=True)
class Table:
    """A table: header cells and rows of cells (strings), with an optional caption."""

    header: Sequence[str]
    rows: Sequence[Sequence[str]]
    caption: str = ""

    def __post_init__(self) -> None:
        for row in self.rows:
            if len(row) != len(self.header):
                raise ValueError(f"Table row {list(row)!r} has {len(row)} cells, header {len(self.header)}")


@dataclass(frozen=True)
class Card:
    """A plain-language card: title, then (label, text) entries; ``highlight`` marks the winner."""

    title: str
    entries: Sequence[tuple[str, str]]
    highlight: bool = False


@dataclass(frozen=True)
class Section:
    """A heading, paragraphs of text, tables, cards and images (PNG paths or (path, caption))."""

    heading: str
    text: Sequence[str] = ()
    tables: Sequence[Table] = ()
    cards: Sequence[Card] = ()
    images: Sequence[Path | tuple[Path, str]] = field(default_factory=tuple)
    verdict: str = ""


def _img(path: Path, caption: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
    return f'<figure><img alt="{html.escape(caption or Path(path).stem)}" src="data:image/png;base64,{data}">{cap}</figure>'


def _table(t: Table) -> str:
    out = ['<div class="scroll"><table>']
    if t.caption:
        out.append(f"<caption>{html.escape(t.caption)}</caption>")
    out.append("<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in t.header) + "</tr>")
    for row in t.rows:
        out.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>")
    out.append("</table></div>")
    return "\n".join(out)


def _card(c: Card) -> str:
    cls = "card best" if c.highlight else "card"
    body = "".join(f"<p><b>{html.escape(k)}:</b> {html.escape(v)}</p>" for k, v in c.entries)
    return f'<div class="{cls}"><h3>{html.escape(c.title)}</h3>{body}</div>'


def _measures(body: str) -> str:
    """A definition list of the MEASURES labels that ``body`` uses ('' if none)."""
    used = [k for k in MEASURES if re.search(r"(?<!test )(?<!train )" + re.escape(html.escape(k)), body)]
    if not used:
        return ""
    items = "".join(f"<dt>{html.escape(k)}</dt><dd>{html.escape(MEASURES[k])}</dd>" for k in used)
    return f'<h2 id="measures">What the numbers mean</h2><dl class="measures">{items}</dl>'


def render(*, title: str, sections: Sequence[Section], subtitle: str = "") -> str:
    """The page as one HTML string (images read from disk and embedded), the labels of the
    model errors it shows defined after the first section."""
    head = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    if subtitle:
        head.append(f'<p class="muted">{html.escape(subtitle)}</p>')
    seen: dict[str, int] = {}
    bodies = []
    for s in sections:
        a = anchor(s.heading)
        seen[a] = seen.get(a, 0) + 1
        bodies.append(_section(s, a if seen[a] == 1 else f"{a}-{seen[a]}"))
    glossary = _measures("\n".join(bodies))
    if glossary:
        bodies.insert(min(1, len(bodies)), glossary)
    return "\n".join([*head, *bodies, "</body></html>"])


def anchor(heading: str) -> str:
    """The id of a section's heading: its words in lower case joined by '-' (a link target for #id;
    a heading that comes again gets -2, -3, ...)."""
    return "-".join(re.findall(r"[a-z0-9]+", heading.lower()))


def _section(s: Section, ident: str) -> str:
    parts = [f'<h2 id="{ident}">{html.escape(s.heading)}</h2>']
    if s.verdict:
        parts.append(f'<p class="verdict">{html.escape(s.verdict)}</p>')
    parts.extend(f"<p>{html.escape(p)}</p>" for p in s.text)
    parts.extend(_table(t) for t in s.tables)
    parts.extend(_card(c) for c in s.cards)
    for img in s.images:
        path, caption = img if isinstance(img, tuple) else (img, "")
        parts.append(_img(Path(path), caption))
    return "\n".join(parts)


def write_report(path: str | Path, *, title: str, sections: Sequence[Section], subtitle: str = "") -> Path:
    """Render and write the page to ``path`` atomically; returns the path."""
    path = Path(path)
    atomic_write(path, render(title=title, sections=sections, subtitle=subtitle))
    return path
