"""Render a demo's report.html in headless Chromium and draw the demo's before/after picture.

    python scripts/render_report.py [DEMO_FOLDER] [--img-dir docs/img] [--chromium PATH]

DEMO_FOLDER (default ./rotpend-demo) is what ``rotpend demo --out`` wrote: report.html and
results.json. Written to --img-dir (default docs/img of this checkout):

- report-desktop.png, report-mobile.png: the top of the page at 1280 and 390 px width;
- report-round1.png, report-control.png: round 1's diagnosis section (where the model fails, the
  candidates' ranking) and the control section at 1280 px, each cut out of the page with its style;
- demo-error-by-round.png: test NRMSE from rest per run and signal for each model of the rounds.

Before the screenshots, the page's own width is measured at 390 and 1280 px: Chromium loads the
report in a frame of that width inside a measuring page (the report itself stays script-free) and
prints the frame document's scrollWidth. A report wider than its frame (it would scroll sideways)
is an error (exit 1). Screenshots are reduced to a 256-colour palette to stay small.
"""

from __future__ import annotations

import argparse
import html
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WIDTHS = {"desktop": (1280, 1800), "mobile": (390, 1800)}
SECTIONS = {"round1": "Round 1: which physical effect is missing", "control": "Control on the final twin"}
TIMEOUT = 120  # s per Chromium call (a report of ~2 MB of inline PNG loads in a few seconds)


def chromium_path(given: str | None = None) -> str | None:
    """The Chromium executable: ``given``, else chromium / chromium-browser on PATH, else None."""
    if given:
        return given
    return shutil.which("chromium") or shutil.which("chromium-browser")


def _run(chromium: str, *args: str) -> str:
    cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", *args]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {done.returncode}: {done.stderr.strip()[-500:]}")
    return done.stdout


def page_width(chromium: str, report: Path, width: int) -> tuple[int, int]:
    """(scrollWidth, clientWidth) in CSS px of ``report`` laid out in a frame ``width`` px wide."""
    probe = f"""<!DOCTYPE html><html><body style="margin:0">
<iframe id="f" src="{html.escape(report.resolve().as_uri())}" style="width:{width}px;height:800px;border:0"></iframe>
<script>
document.getElementById("f").addEventListener("load", function () {{
  var d = this.contentDocument.documentElement;
  document.body.setAttribute("data-width", d.scrollWidth + " " + d.clientWidth);
}});
</script></body></html>"""
    with tempfile.TemporaryDirectory() as tmp:
        page = Path(tmp) / "probe.html"
        page.write_text(probe)
        dom = _run(chromium, "--allow-file-access-from-files", "--virtual-time-budget=20000", "--dump-dom",
                   page.as_uri())  # fmt: skip
    found = re.search(r'data-width="(\d+) (\d+)"', dom)
    if found is None:
        raise RuntimeError(f"Chromium did not measure {report}: the frame never loaded")
    return int(found.group(1)), int(found.group(2))


def section_page(text: str, heading: str) -> str:
    """The report's page with only its first section headed ``heading`` (to the next h2)."""
    head, _, body = text.partition("<h1>")
    found = re.search(r"<h2[^>]*>" + re.escape(html.escape(heading)) + "</h2>", body)
    if found is None:
        raise ValueError(f"the report has no section {heading!r}")
    start = found.start()
    end = body.find("<h2", start + 1)
    return head + body[start : end if end > 0 else len(body)] + "</body></html>"


def screenshot(chromium: str, report: Path, out: Path, size: tuple[int, int], section: str = "") -> Path:
    """A ``size`` (width, height) screenshot of the top of ``report`` (or of its first section
    headed ``section``, cut out with the page's own style), as a palette PNG."""
    from PIL import Image

    with tempfile.TemporaryDirectory() as tmp:
        page = report
        if section:
            page = Path(tmp) / "section.html"
            page.write_text(section_page(report.read_text(), section))
        raw = Path(tmp) / "shot.png"
        _run(chromium, f"--window-size={size[0]},{size[1]}", f"--screenshot={raw}", "--virtual-time-budget=10000",
             page.resolve().as_uri())  # fmt: skip
        with Image.open(raw) as img:
            out.parent.mkdir(parents=True, exist_ok=True)
            img.convert("RGB").quantize(colors=256).save(out, optimize=True)
    return out


def error_by_round(results: Path, out: Path) -> Path:
    """demo-error-by-round.png from the demo's results.json (identification.demo.results_json)."""
    from identification.plots import plot_error_by_round

    doc = json.loads(results.read_text())
    rows = [
        (r["run"].replace(" (test)", ""), [float("nan") if v is None else v for v in r["nrmse"]])
        for r in doc["nrmse_from_rest"]
        if r["run"].endswith("(test)")
    ]
    if not rows:
        raise ValueError(f"{results}: no test runs in nrmse_from_rest")
    title = "Test runs, NRMSE from rest: the identified model, then each effect the diagnosis added"
    return plot_error_by_round(rows, doc["models"], out, title=title)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", nargs="?", type=Path, default=Path("rotpend-demo"),
                        help="the demo's output folder (default ./rotpend-demo)")  # fmt: skip
    parser.add_argument("--img-dir", type=Path, default=ROOT / "docs" / "img", help="where the PNGs go")
    parser.add_argument("--chromium", help="Chromium executable (default: chromium on PATH)")
    args = parser.parse_args(argv)
    report, results = args.folder / "report.html", args.folder / "results.json"
    for path in (report, results):
        if not path.is_file():
            print(f"{path}: not found (run `rotpend demo --out {args.folder}` first)", file=sys.stderr)
            return 2
    chromium = chromium_path(args.chromium)
    if chromium is None or not Path(shutil.which(chromium) or chromium).exists():
        print(f"chromium: not found ({args.chromium or 'PATH'}); install the Debian package chromium", file=sys.stderr)
        return 2
    written = [error_by_round(results, args.img_dir / "demo-error-by-round.png")]
    too_wide = []
    for name, (width, height) in WIDTHS.items():
        scroll, client = page_width(chromium, report, width)
        print(f"{name}: page {scroll} px wide in a {client} px frame")
        if scroll > client:
            too_wide.append(f"{name}: {scroll} px > {client} px")
        written.append(screenshot(chromium, report, args.img_dir / f"report-{name}.png", (width, height)))
    for name, section in SECTIONS.items():
        try:
            written.append(screenshot(chromium, report, args.img_dir / f"report-{name}.png", (1280, 1400), section))
        except ValueError as err:  # section_page: a report without the section
            print(f"{report}: {err}", file=sys.stderr)
            return 2
    for path in written:
        print(f"{path}: {path.stat().st_size // 1024} KB")
    if too_wide:
        print("the report scrolls sideways: " + "; ".join(too_wide), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
