"""The reports in a real browser: headless Chromium (Debian's), driven by playwright from PyPI.

`make report-check` installs both and checks the paper's and a speed run's report; here the
same check runs on a small run, and on a page made bad on purpose, so the check can fail.
"""

from __future__ import annotations

import base64
import shutil

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pytest

from mpcbench.bench.cli import main
from mpcbench.bench.record import folder
from mpcbench.reports import plots

from .test_changes import slowed_history  # noqa: F401 - the fixture
from .test_reports import obstacle_run  # noqa: F401 - the fixture

pytest.importorskip("playwright", reason="playwright is not installed: `make report-check` installs it")
if not (shutil.which("chromium") or shutil.which("chromium-browser")):
    pytest.skip("no Chromium: `make report-check` installs Debian's chromium", allow_module_level=True)

from mpcbench.reports import browser


def test_a_run_report_passes_in_chromium(obstacle_run, capsys):  # noqa: F811
    assert main(["report", str(obstacle_run), "--check"]) == 0
    out = capsys.readouterr().out
    assert "1 of 1 reports pass" in out and "0 network requests" in out and "FAIL" not in out
    shot = obstacle_run / "screenshots" / "report.png"
    assert shot.stat().st_size > 50_000
    assert "screenshots/report.png" in folder.manifest(obstacle_run).get("files", [])  # its own file now
    assert folder.is_ours(obstacle_run)  # so --overwrite may clear the folder


def test_the_check_fails_a_page_a_reader_could_not_read(tmp_path):
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot([0, 1], [0, 1])
    ax.tick_params(labelsize=4)  # 4 pt at 200 dpi, shown at half size: 5.6 px
    img = plots.png(fig)
    data = base64.b64encode(img.data).decode()
    wide = "<table><tr>" + "".join(f"<td>column{i:03d}</td>" for i in range(60)) + "</tr></table>"
    page = tmp_path / "bad.html"
    page.write_text(
        "<!DOCTYPE html><html><body>"
        f"{wide}"
        f'<img alt="squeezed" style="width:300px" data-font-pt="{img.font_pt:g}" data-dpi="{img.dpi:g}" '
        f'src="data:image/png;base64,{data}">'
        '<img alt="remote" src="http://192.0.2.1/figure.png">'
        "</body></html>")
    [outcome] = browser.run([page])
    failures = "\n".join(outcome.failures)
    assert "no sideways scroll" in failures
    assert "image 'squeezed': shown at" in failures and "image 'squeezed': smallest text" in failures
    assert "1 network requests" in failures
    assert "image 'remote' did not load" in failures
    assert (tmp_path / "screenshots" / "bad.png").is_file()
    assert browser.main([str(page)]) == 1


def test_a_missing_browser_is_one_line_and_exit_2(obstacle_run, tmp_path, capsys):  # noqa: F811
    assert main(["report", str(obstacle_run), "--check", "--chromium", str(tmp_path / "no-chromium")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--check" in err[0] and "no-chromium" in err[0] and "no such file" in err[0]


def test_the_results_site_passes_in_chromium(slowed_history, tmp_path, capsys):  # noqa: F811
    site = tmp_path / "site"
    assert main(["site", str(site), "--db", str(slowed_history), "--check"]) == 0
    out = capsys.readouterr().out
    assert "5 of 5 reports pass" in out and "0 network requests" in out and "FAIL" not in out
    shots = sorted(p.relative_to(site).as_posix() for p in site.rglob("*.png"))
    assert len(shots) == 5 and set(shots) <= set(folder.manifest(site).get("files", []))
