"""The reports as a reader meets them: order, formatting, figures, collisions, speed summaries, compare."""

from __future__ import annotations

import math
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from mpcbench.bench.cli import main
from mpcbench.bench.judge.compare import compare
from mpcbench.bench.record.store import load_run
from mpcbench.reports import html, markdown, plots, speed
from mpcbench.reports.document import NA, Document, Image, Table, cell, sig, table_cells
from mpcbench.reports.report import collision_text

from .test_compare import _copy


@pytest.fixture(scope="module")
def obstacle_run(tmp_path_factory):
    """fig8-9 (obstacle, a corner cut between samples) and fig7, two fast backends, one run."""
    out = tmp_path_factory.mktemp("runs") / "obstacle"
    assert main(["run", "--scenarios", "fig7,fig8-9", "--solvers", "rti-osqp,sqp-osqp", "--out", str(out),
                 "--quiet", "--no-history"]) == 0
    return out


# -- cells and tables ---------------------------------------------------------------------------
def test_cells_never_show_inf_or_nan_and_times_keep_three_digits():
    assert [cell(v, ".4g") for v in (math.inf, -math.inf, math.nan, None, "")] == [NA] * 5
    assert [sig(v) for v in (1234.5, 12.345, 0.28349, 0.0012345, 0.0)] == ["1234", "12.3", "0.283", "0.00123", "0"]
    assert cell(True, "") == "yes" and cell(7, "") == "7" and cell(0.5, ".0%") == "50%"


def test_numeric_columns_are_right_aligned_in_both_renderings():
    frame = pd.DataFrame({"backend": ["ipopt-ms", "rti-osqp"], "median [ms]": [1.7234, np.nan],
                          "clearance [m]": [np.inf, -0.0067]})
    table = Table("t", frame, formats={"median [ms]": "sig3"})
    _headers, rows, numeric = table_cells(table)
    assert numeric == [False, True, True]
    assert rows == [["ipopt-ms", "1.72", NA], ["rti-osqp", NA, "-0.0067"]]
    md = markdown.table_markdown(table)
    assert re.search(r"\|:-+\|-+:\|-+:\|", md.replace(" ", "")), md  # left, right, right
    page = html.table_html(table)
    assert page.startswith('<div class="tbl-title">t</div>\n<div class="scroll">')  # scrolls in its own box
    assert '<td class="num nw">1.72</td>' in page and "inf" not in page and "nan" not in page


def test_hyphenated_names_never_break_in_html():
    text = html.inline("fig3/ipopt-ms 31 steps vs `rti-osqp`")
    assert '<span class="nw">fig3/ipopt-ms</span>' in text
    assert '<code><span class="nw">rti-osqp</span></code>' in text


# -- figures ------------------------------------------------------------------------------------
def test_log_ticks_are_plain_numbers():
    want = ["1000", "200", "12.5", "0.002", "1e-08"]
    assert [plots.plain(v) for v in (1000.0, 200.0, 12.5, 0.002, 1e-8)] == want
    for lo, hi in ((1.2, 3.5), (0.2, 40.0), (5.6e-9, 6.4e-9), (1e-8, 1e2), (1.0, 2000.0)):
        fig, ax = plt.subplots()
        ax.plot([0, 1], [lo, hi])
        ax.set_yscale("log")
        plots.plain_log_ticks(ax.yaxis)
        fig.canvas.draw()
        labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
        plt.close(fig)
        assert len(labels) >= 2, (lo, hi, labels)
        assert not any("$" in t or "\\times" in t or "10^" in t or "e+" in t for t in labels), labels


def test_every_figure_is_rendered_at_2x_with_readable_text(obstacle_run):
    from mpcbench.bench import api
    from mpcbench.bench.record import schema
    from mpcbench.reports.report import build_report

    run = load_run(obstacle_run)
    doc = build_report({"results": run.results, "steps": run.steps}, run.meta, schema.report_columns())
    figures = doc.figures()
    assert len(figures) >= 5
    for fig in figures:
        img = fig.image
        assert img.width >= 1000 and img.width <= plots.MAX_WIDTH_PX, (fig.title, img.width)
        # shown at half its width: the smallest text, font_pt * dpi / 72 / 2, stays >= 9 px
        assert img.font_pt * img.dpi / 72 / 2 >= 9, (fig.title, img.font_pt, img.dpi)
    assert api.kind_of(run.meta) == "run"


def test_captions_say_what_is_drawn(obstacle_run):
    from mpcbench.bench.record import schema
    from mpcbench.reports.report import build_report

    run = load_run(obstacle_run)
    doc = build_report({"results": run.results, "steps": run.steps}, run.meta, schema.report_columns())
    captions = {f.name: f.caption for f in doc.figures()}
    assert "obstacle" in captions["fig8-9-trajectory.png"] and "obstacle" not in captions["fig7-trajectory.png"]
    assert "2 backends overlaid" in captions["fig7-trajectory.png"]
    assert "red x" in captions["fig8-9-trajectory.png"]  # the corner cut is marked where it is


def test_trend_labels_are_dates_and_distinct():
    history = pd.DataFrame({"run_id": ["a1", "b2", "c3"], "date": ["2026-12-13T06:25:01+00:00"] * 2
                            + ["2026-12-14T07:00:00+00:00"], "commit": ["3043e08"] * 3,
                            "scenario": "fig7", "variant": "", "solver": "rti-osqp",
                            "solve_time_median_s": [1e-3, 1.1e-3, 0.9e-3], "steps": 32})
    labels = plots.run_labels(history)
    assert len(set(labels)) == 3 and labels[2] == "2026-12-14 07:00\n3043e08"
    assert labels[0].startswith("2026-12-13 06:25\n3043e08\nrun ")
    assert isinstance(plots.trend(history), Image)


# -- report structure ---------------------------------------------------------------------------
def test_the_report_opens_on_a_verdict_and_contents_and_ends_on_the_run(obstacle_run):
    md = (obstacle_run / "report.md").read_text()
    first = md.split("\n## ")[0]
    assert first.count("\n- ") == 3 and "Fastest that succeeded" in first
    assert "1. [Scoreboard](#scoreboard)" in first
    sections = re.findall(r"^## (.+)$", md, re.M)
    assert sections[0] == "Scoreboard" and sections[-1] == "Run"
    assert md.rstrip().split("\n### ")[-1].startswith("Run metadata, backend settings and package versions")
    page = (obstacle_run / "report.html").read_text()
    assert page.index('<ul class="verdict">') < page.index("<nav>") < page.index('id="scoreboard"')
    assert "<details><summary>Run metadata" in page and page.index("<details>") > page.index('id="speed"')
    assert "| termination" in md.replace("  ", " ") or "termination" in md
    assert " inf " not in md and " nan " not in md


def test_collisions_are_explained_with_depth_and_place(obstacle_run):
    run = load_run(obstacle_run)
    hit = run.results[run.results.status == "collision"]
    assert len(hit) == 2 and set(hit.collision_at) == {"between samples"}
    np.testing.assert_allclose(hit.collision_depth, -hit.min_clearance)
    assert hit.collision_depth.between(1e-3, 1e-2).all()
    free = run.results[run.results.scenario == "fig7"]
    assert (free.collision_depth == 0).all() and (free.collision_at == "").all()
    text, table = collision_text(run.results)
    assert text.startswith("2 episodes end `collision`: the robot's path cut at most ")
    assert "between samples in 2 and at a node in 0" in text and list(table["where"]) == ["between samples"] * 2
    assert "Collisions" in (obstacle_run / "report.md").read_text()


def _results(rows):
    base = {"variant": "", "profile": "default", "warm_start": "shifted", "failed": False, "dt": 0.2,
            "status": "converged", "converged": True, "success_rate": 1.0, "succeeded": True, "lacks": ""}
    return pd.DataFrame([base | r for r in rows])


def test_the_scoreboard_ranks_on_the_episodes_every_backend_ran():
    # "slow" ran 4 problems at 2 ms, "fast" those 4 at 1 ms and 11 more at 10 ms: on all its
    # episodes "fast" would look slower; on the 4 common ones it is twice as fast.
    rows = [{"scenario": f"s{i}", "solver": "slow", "solve_time_median_s": 2e-3} for i in range(4)]
    rows += [{"scenario": f"s{i}", "solver": "fast", "solve_time_median_s": 1e-3 if i < 4 else 1e-2}
             for i in range(15)]
    results = _results(rows)
    steps = pd.DataFrame({"solver": ["fast", "slow"], "steady": True, "solve_time_s": [1e-3, 2e-3]})
    board, n_common = speed.scoreboard(results, steps)
    assert n_common == 4
    assert list(board.backend) == ["fast", "slow"]
    expected = speed.shifted_geomean(np.full(4, 2e-3)) / speed.shifted_geomean(np.full(4, 1e-3))
    assert board["times the fastest"].tolist() == pytest.approx([1.0, expected])
    assert "`fast`" in speed.fastest_line(board, n_common) and "4 episodes" in speed.fastest_line(board, n_common)


def test_the_verdict_names_what_a_faster_backend_lacks_in_the_same_line():
    from mpcbench.bench.judge.attribution import RULES, judge

    ref = {"status": "collision", "termination": "converged", "closed_loop_cost": 10.0, "control_variation": 1.4}
    chatter = {"status": "converged", "termination": "converged", "profile": "default", "success_rate": 0.9,
               "closed_loop_cost": 10.1, "control_variation": 20.9}
    assert judge(ref, chatter) == (False, "control variation 21 against the reference's 1.4")
    assert judge(ref, chatter | {"success_rate": 0.0}) == (False, "0 % of its steps are accurate")
    assert judge(ref, chatter | {"closed_loop_cost": 12.0}) == (False, "closed-loop cost 1.20 x the reference's")
    good = chatter | {"control_variation": 1.5}
    assert judge(ref, good) == (True, "")
    assert judge(ref, good | {"status": "collision", "collision_depth": 9.5e-6}) == (
        False, "a collision, 0.0095 mm cut")
    assert RULES["high-accuracy"].cost_ratio < RULES["default"].cost_ratio < RULES["low-accuracy"].cost_ratio
    rows = [{"scenario": f"s{i}", "solver": "exact", "solve_time_median_s": 2.6e-3} for i in range(2)]
    rows += [{"scenario": "s0", "solver": "rti", "solve_time_median_s": 1e-3},
             {"scenario": "s1", "solver": "rti", "solve_time_median_s": 1e-3, "succeeded": False,
              "lacks": "0 % of its steps are accurate", "success_rate": 0.0}]
    results = _results(rows)
    steps = pd.DataFrame({"solver": ["exact", "rti"], "steady": True, "solve_time_s": [2.6e-3, 1e-3]})
    board, n_common = speed.scoreboard(results, steps)
    line = speed.fastest_line(board, n_common, results)
    assert line.startswith("Fastest that succeeded most often (100 %): `exact`;")
    assert "`rti` is 2.6x faster but succeeds in 50 %, short on s1 (0 % of its steps are accurate)" in line


def test_speed_targets_name_the_fastest_non_acados_backend_and_both_acados_times():
    times = {"ipopt-ms": 2e-3, "fatrop-ms": 1e-3, "rti-osqp": 2.5e-4, "rti-osqp-codegen": 1.2e-4,
             "acados-rti": 2e-4}
    results = _results([{"scenario": "fig7", "solver": n, "solve_time_median_s": t} for n, t in times.items()])
    steps = pd.DataFrame({"solver": "acados-rti", "scenario": "fig7", "steady": True, "solve_time_s": 2e-4,
                          "reported_time_s": [1e-4, 1e-4]})
    table = speed.target_table(results, steps).set_index("ratio")
    assert table.loc["fatrop-ms : ipopt-ms", "times"] == pytest.approx(0.5)
    assert table.loc["fatrop-ms : ipopt-ms", "holds"] == "no"  # target 0.45
    assert table.loc["rti-osqp : acados-rti", "holds"] == "yes"  # 1.25 <= 1.5
    assert table.loc["rti-osqp-codegen : acados-rti", "times"] == pytest.approx(0.6)
    own = table.loc["rti-osqp-codegen : acados-rti's own time_tot"]
    assert own["times"] == pytest.approx(1.2) and own["holds"] == "no"
    assert "ipopt-ms : acados-rti" not in table.index
    assert set(table.scenario) == {"fig7"}
    # a backend on libraries built here is named, and beside it the fastest on pip's libraries
    times |= {"rti-hpipm-c-native": 1e-4, "acados-rti-tuned": 1.5e-4}
    results = _results([{"scenario": "fig7", "solver": n, "solve_time_median_s": t} for n, t in times.items()])
    table = speed.target_table(results, steps).set_index("ratio")
    assert table.loc["rti-hpipm-c-native : acados-rti-tuned", "holds"] == "yes"
    assert table.loc["rti-osqp-codegen : acados-rti-tuned", "times"] == pytest.approx(0.8)


def test_performance_profile_ratios_and_failures():
    rows = [{"scenario": "a", "solver": "x", "solve_time_median_s": 1e-3},
            {"scenario": "a", "solver": "y", "solve_time_median_s": 3e-3},
            {"scenario": "b", "solver": "x", "solve_time_median_s": 2e-3, "failed": True},
            {"scenario": "b", "solver": "y", "solve_time_median_s": 4e-3, "success_rate": 0.5}]
    ratios, n = speed.performance_profile(_results(rows))
    assert n == 2
    assert ratios.loc[("a", "", "default", "shifted")].tolist() == [1.0, 3.0]
    assert ratios.loc[("b", "", "default", "shifted"), "x"] == math.inf  # a failed episode never counts
    assert ratios.loc[("b", "", "default", "shifted"), "y"] == 1.0
    accurate, _ = speed.performance_profile(_results(rows), accurate_only=True)
    assert np.isnan(accurate.loc[("b", "", "default", "shifted")]).all()  # nobody solved b accurately


def test_the_paper_table_states_its_rule_once_with_units(tmp_path):
    from mpcbench.bench.studies import paper

    assert paper.times(357089.2) == "357,089 times" and paper.times(1.94) == "1.9 times"
    rule = paper.TOLERANCE_RULE
    assert "max(2, 10 %)" in rule and "25%" in rule
    claims = paper.CLAIMS
    assert all(re.search(r"steps|m\b|same path|converges|stuck|qualitative|exist", c.paper) for c in claims)


# -- compare ------------------------------------------------------------------------------------
def test_a_renamed_scenario_still_pairs_by_its_configuration(obstacle_run, tmp_path, capsys):
    def rename(run):
        for df in (run.results, run.steps):
            df["scenario"] = df.scenario.replace({"fig7": "fig7-renamed"})
        run.meta["scenarios"]["fig7-renamed"] = run.meta["scenarios"].pop("fig7") | {"name": "fig7-renamed"}
        renamed = run.results.scenario == "fig7-renamed"  # the name is part of config_key
        run.results.loc[renamed, "config_key"] = run.results.config_key[renamed] + "x"
    new = _copy(obstacle_run, tmp_path / "renamed", rename)
    c = compare(load_run(obstacle_run), load_run(new))
    assert len(c.pairs) == 4 and c.only_base.empty and c.only_new.empty
    assert set(c.pairs.matched_by) == {"config", "config, renamed"}
    assert main(["compare", str(obstacle_run), str(new), "--match", "label", "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "compared 2 episodes (2 only in base, 2 only in new)" in out
    assert main(["compare", str(obstacle_run), str(new), "--match", "config", "--out", str(tmp_path / "c2")]) == 0
    out = capsys.readouterr().out
    assert "compared 4 episodes (0 only in base, 0 only in new, 2 paired by configuration across a rename)" in out
    md = (tmp_path / "c2" / "compare.md").read_text()
    assert "## Renamed scenarios" in md and "fig7-renamed" in md and "## Episodes in one run only" not in md


def test_one_episode_is_compared_in_the_singular(obstacle_run, tmp_path, capsys):
    def keep_one(run):
        keep = run.results.index[:1]
        run.results = run.results.loc[keep].reset_index(drop=True)
    new = _copy(obstacle_run, tmp_path / "one", keep_one)
    main(["compare", str(new), str(new)])
    assert "compared 1 episode (" in capsys.readouterr().out


def test_document_flattens_details_for_figures_and_contents():
    from mpcbench.reports.document import Details, Heading, Text

    doc = Document("t")
    doc.add(Heading("A"), Details("More", [Heading("B"), Text("x")]))
    assert [h.text for h in doc.sections()] == ["A", "B"]
    assert "<details><summary>More</summary>" in html.render(doc) and "### More" in markdown.render(doc)


def test_a_run_whose_every_episode_crashed_still_gets_its_report(tmp_path, capsys):
    from mpcbench.solvers import registry
    from mpcbench.solvers.registry import BackendSpec

    registry.register("boom", BackendSpec("no_such_module_anywhere:Nope", description="always crashes"))
    try:
        out = tmp_path / "crashed"
        assert main(["run", "--scenarios", "fig7", "--solvers", "boom", "--out", str(out), "--no-history",
                     "--quiet", "--jobs", "1"]) == 0
    finally:
        registry.REGISTRY.pop("boom")
    md = (out / "report.md").read_text()
    assert "- Outcomes: crashed 1." in md
    row = next(line for line in md.splitlines() if line.startswith("| fig7") and "boom" in line)
    assert "crashed" in row and "-1" not in row  # a crash measured no steps: a dash, not -1


def test_speed_ratios_compare_the_same_problems():
    rows = [{"scenario": "s", "variant": v, "solver": "fast", "solve_time_median_s": t}
            for v, t in (("a", 1e-3), ("b", 1e-3), ("c", 9e-3))]
    rows += [{"scenario": "s", "variant": v, "solver": "slow", "solve_time_median_s": 2e-3} for v in ("a", "b")]
    table = speed.ratio_table(_results(rows), {"fast": {"reference": "slow"}, "slow": {}})
    [row] = table.to_dict("records")
    assert row["problems"] == 2 and row["times"] == pytest.approx(0.5)  # variant c, which slow lacks, is out
