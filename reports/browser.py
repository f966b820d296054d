"""Open mpcbench's HTML reports in headless Chromium, as a reader would, and check them.

    mpcbench report RUN --check          (the run's report; screenshots recorded in its folder)
    python -m mpcbench.reports.browser REPORT.html [...] [--chromium PATH]

For each report, at a 1400x900 viewport:
- the page must not scroll sideways (wide tables scroll inside their own box);
- every image is displayed at no less than half its natural width;
- no image's text is under 9 CSS px: the report writes each figure's smallest font size
  (points) and its dpi on the <img> (data-font-pt, data-dpi), so the displayed size of that
  text is font_pt * dpi / 72 * (displayed width / natural width);
- no network request is made (everything is embedded; any http(s) request is refused and
  counted);
- a full-page screenshot is saved as screenshots/<report>.png in the report's folder.

Playwright from PyPI drives Debian's `chromium` (its own browser download does not work
offline); `make report-check` installs both. Prints one line per check and exits 1 when a
check fails, 2 when the browser cannot be started.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BROWSER_HINT = ("install playwright (`pip install playwright`, in the test extra) and Debian's chromium "
                "(`make report-check` does both)")
VIEWPORT: Any = {"width": 1400, "height": 900}
MIN_SCALE = 0.5  # displayed / natural width
MIN_TEXT_PX = 9.0
# Chromium as the machine's probe starts it: without the background-networking flags it
# tries Google's hosts at every start, and those requests would be counted against the page.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]

MEASURE = """() => {
  const root = document.scrollingElement;
  const images = [...document.images].map(img => ({
    alt: img.alt, natural: img.naturalWidth, shown: img.getBoundingClientRect().width,
    font_pt: parseFloat(img.dataset.fontPt || "NaN"), dpi: parseFloat(img.dataset.dpi || "NaN"),
  }));
  return {scroll_width: root.scrollWidth, client_width: root.clientWidth, images: images};
}"""


@dataclass
class Outcome:
    """What one report showed."""

    report: Path
    screenshot: Path | None = None
    failures: list[str] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)


def find_chromium(given: str | None) -> str:
    """The Chromium executable: ``given`` (which must exist), else $CHROMIUM, else Debian's on PATH."""
    if given:
        if not Path(given).is_file():
            raise BrowserMissing(f"chromium = {given!r}: no such file")
        return given
    for candidate in (os.environ.get("CHROMIUM"), shutil.which("chromium"), shutil.which("chromium-browser")):
        if candidate and Path(candidate).exists():
            return candidate
    raise BrowserMissing(f"no Chromium found: {BROWSER_HINT}, or pass --chromium PATH")


class BrowserMissing(RuntimeError):
    """Chromium or playwright is not installed, or the browser does not start."""


def check_page(page: object, report: Path, shots: Path) -> Outcome:
    """Load ``report`` in ``page`` and check it (see the module's docstring)."""
    out = Outcome(report)
    requests: list[str] = []

    def route(r: object) -> None:
        url = r.request.url  # type: ignore[attr-defined]
        if url.startswith(("file:", "data:", "about:")):
            r.continue_()  # type: ignore[attr-defined]
        else:
            requests.append(url)
            r.abort()  # type: ignore[attr-defined]

    page.route("**/*", route)  # type: ignore[attr-defined]
    page.goto(report.resolve().as_uri(), wait_until="load")  # type: ignore[attr-defined]
    m = page.evaluate(MEASURE)  # type: ignore[attr-defined]
    page.unroute("**/*")  # type: ignore[attr-defined]
    shots.mkdir(parents=True, exist_ok=True)
    out.screenshot = shots / f"{report.stem}.png"
    page.screenshot(path=str(out.screenshot), full_page=True)  # type: ignore[attr-defined]

    def check(ok: bool, line: str) -> None:
        out.lines.append(("ok    " if ok else "FAIL  ") + line)
        if not ok:
            out.failures.append(line)

    check(m["scroll_width"] <= m["client_width"],
          f"page width {m['scroll_width']} px in a {m['client_width']} px window (no sideways scroll)")
    check(not requests, f"{len(requests)} network requests" + (f": {requests[:3]}" if requests else ""))
    check(bool(m["images"]) or "report" not in report.name, f"{len(m['images'])} images")
    for img in m["images"]:
        if not img["natural"]:
            check(False, f"image {img['alt']!r} did not load")
            continue
        scale = img["shown"] / img["natural"]
        check(scale >= MIN_SCALE, f"image {img['alt']!r}: shown at {scale:.2f} of its {img['natural']} px")
        if img["font_pt"] != img["font_pt"] or img["dpi"] != img["dpi"]:
            check(False, f"image {img['alt']!r}: no data-font-pt / data-dpi to measure its text by")
            continue
        text_px = img["font_pt"] * img["dpi"] / 72.0 * scale
        check(text_px >= MIN_TEXT_PX, f"image {img['alt']!r}: smallest text {text_px:.1f} px "
              f"({img['font_pt']:g} pt at {img['dpi']:g} dpi, scale {scale:.2f})")
    return out


def available(chromium: str | None = None) -> str:
    """The Chromium executable ``run`` would drive, or ``BrowserMissing`` (playwright or the browser absent)."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        raise BrowserMissing(f"playwright is not installed: {BROWSER_HINT}") from None
    return find_chromium(chromium)


def run(reports: list[Path], chromium: str | None = None) -> list[Outcome]:
    """Check every report in one browser; screenshots go to ``screenshots/`` in each report's folder."""
    exe = available(chromium)
    from playwright.sync_api import sync_playwright

    outcomes = []
    with sync_playwright() as p:
        try:
            browser = p.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS)
        except Exception as exc:
            raise BrowserMissing(f"{exe} did not start: {str(exc).splitlines()[0]}") from None
        try:
            for report in reports:
                page = browser.new_page(viewport=VIEWPORT)
                outcomes.append(check_page(page, report, report.parent / "screenshots"))
                page.close()
        finally:
            browser.close()
    return outcomes


def summary(outcomes: list[Outcome]) -> str:
    """Every check's line, per report, and a last line counting the reports that pass."""
    lines = []
    for o in outcomes:
        lines.append(f"{o.report}: screenshot {o.screenshot}")
        lines += ["  " + line for line in o.lines]
    failed = sum(bool(o.failures) for o in outcomes)
    return "\n".join([*lines, f"{len(outcomes) - failed} of {len(outcomes)} reports pass"])


def main(argv: list[str] | None = None) -> int:
    """``python -m mpcbench.reports.browser``: check any HTML files."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("reports", nargs="+", type=Path, help="report.html files or run folders")
    parser.add_argument("--chromium", help="Chromium executable (default: $CHROMIUM or chromium on PATH)")
    parser.add_argument("--json", type=Path, help="also write the outcome as JSON here")
    args = parser.parse_args(argv)
    reports = []
    for r in args.reports:
        found = sorted(r.glob("*.html")) if r.is_dir() else [r]
        if not found or not all(f.is_file() for f in found):
            print(f"report check: no HTML report at {r}", file=sys.stderr)
            return 2
        reports += found
    try:
        outcomes = run(reports, args.chromium)
    except BrowserMissing as exc:
        print(f"report check: {exc}", file=sys.stderr)
        return 2
    print(summary(outcomes))
    if args.json:
        args.json.write_text(json.dumps([{"report": str(o.report), "screenshot": str(o.screenshot),
                                          "failures": o.failures, "checks": o.lines} for o in outcomes],
                                        indent=1))
    return 1 if any(o.failures for o in outcomes) else 0


if __name__ == "__main__":
    sys.exit(main())
