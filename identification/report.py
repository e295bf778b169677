"""One self-contained HTML page: tables, plots (PNG as base64 data URIs), cards; inline CSS, no network.

A page is a list of :class:`Section` s; :func:`write_report` renders and writes it atomically
(temporary file + rename), so a failed run never leaves half a report behind.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from identification.dataset import atomic_write

_CSS = """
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
img { max-width: 100%; border: 1px solid #ddd; margin: .5em 0; }
figure { margin: 1em 0; }
figcaption { font-size: .85em; color: #555; }
.card { border: 1px solid #bbb; border-left: 5px solid #3465a4; padding: .5em 1em; margin: .8em 0;
        background: #fafbfd; }
.card.best { border-left-color: #4e9a06; }
.verdict { font-size: 1.1em; padding: .6em 1em; background: #fff7e0; border: 1px solid #e0c060; }
.muted { color: #666; font-size: .85em; }
"""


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
    out = ["<table>"]
    if t.caption:
        out.append(f"<caption>{html.escape(t.caption)}</caption>")
    out.append("<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in t.header) + "</tr>")
    for row in t.rows:
        out.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _card(c: Card) -> str:
    cls = "card best" if c.highlight else "card"
    body = "".join(f"<p><b>{html.escape(k)}:</b> {html.escape(v)}</p>" for k, v in c.entries)
    return f'<div class="{cls}"><h3>{html.escape(c.title)}</h3>{body}</div>'


def render(*, title: str, sections: Sequence[Section], subtitle: str = "") -> str:
    """The page as one HTML string (images read from disk and embedded)."""
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
    ]
    if subtitle:
        parts.append(f'<p class="muted">{html.escape(subtitle)}</p>')
    for s in sections:
        parts.append(f"<h2>{html.escape(s.heading)}</h2>")
        if s.verdict:
            parts.append(f'<p class="verdict">{html.escape(s.verdict)}</p>')
        parts.extend(f"<p>{html.escape(p)}</p>" for p in s.text)
        parts.extend(_table(t) for t in s.tables)
        parts.extend(_card(c) for c in s.cards)
        for img in s.images:
            path, caption = img if isinstance(img, tuple) else (img, "")
            parts.append(_img(Path(path), caption))
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(path: str | Path, *, title: str, sections: Sequence[Section], subtitle: str = "") -> Path:
    """Render and write the page to ``path`` atomically; returns the path."""
    path = Path(path)
    atomic_write(path, render(title=title, sections=sections, subtitle=subtitle))
    return path
