"""Change points across the history, machines kept apart, the results site, compare's detectable change."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pandas as pd
import pytest

from mpcbench.bench.cli import main
from mpcbench.bench.judge import changes, compare
from mpcbench.bench.judge.metrics import median_interval
from mpcbench.bench.record import folder, history, store
from mpcbench.reports import site as sitelib


def frame(times, steps=60, solver="a", scenario="s", machine="m"):
    """A series as the history's trend holds it, one run a day."""
    n = len(times)
    steps = steps if isinstance(steps, list) else [steps] * n
    return pd.DataFrame({"date": [f"2026-01-{i + 1:02d}T00:00:00+00:00" for i in range(n)],
                         "run_id": [f"r{i:02d}" for i in range(n)], "commit": [f"c{i:02d}" for i in range(n)],
                         "scenario": scenario, "variant": "", "solver": solver, "machine": machine,
                         "solve_time_median_s": times, "steps": steps, "succeeded": 1, "success_rate": 1.0})


def noisy(rng, n, sigma, factor=1.0, at=None):
    t = np.exp(rng.normal(0.0, sigma, n)) * 1e-3
    if at is not None:
        t[at - 1:] *= factor
    return t


def test_a_slowdown_is_found_at_its_run_with_its_ratio():
    rng = np.random.default_rng(3)
    found = changes.changes(frame(noisy(rng, 12, 0.05, 2.0, at=7)))
    assert found.metric.tolist() == ["step_time"] and found.first_run.tolist() == [7]
    r = found.iloc[0]
    assert 1.8 < r.ratio < 2.2 and r.ci_low > 1.5 and r.commit_before == "c05" and r.commit == "c06"


def test_a_series_that_did_not_change_has_no_change_point():
    rng = np.random.default_rng(4)
    assert changes.changes(frame(noisy(rng, 12, 0.05))).empty
    assert changes.changes(frame([1e-3] * 10)).empty  # no noise at all: the floor, not a division by 0


def test_the_false_alarms_and_the_power_the_module_states():
    """At most 2 % flagged without a change (8 to 30 runs, 3 to 25 % noise); a 1.6x step found at 12 runs, 10 %."""
    rng = np.random.default_rng(0)
    for n in (8, 12, 30):
        for sigma in (0.03, 0.1, 0.25):
            found = (changes.changes(frame(noisy(rng, n, sigma)), ("step_time",)) for _ in range(150))
            flagged = sum(not f.empty for f in found)
            assert flagged <= 3, (n, sigma, flagged)
    hits = 0
    for _ in range(150):
        found = changes.changes(frame(noisy(rng, 12, 0.10, 1.6, at=7)), ("step_time",))
        hits += found.first_run.tolist() == [7]
    assert hits >= 0.9 * 150


def test_one_odd_run_is_not_a_change_but_a_change_of_steps_is():
    t = np.full(10, 1e-3)
    t[4] = 3e-3  # one slow run
    assert changes.changes(frame(t)).empty
    found = changes.changes(frame(np.full(10, 1e-3), steps=[60] * 5 + [64] * 5))
    assert found.metric.tolist() == ["steps"] and found.first_run.tolist() == [6]
    assert found.ratio.iloc[0] == pytest.approx(64 / 60, rel=1e-3)


def test_a_machine_that_became_slower_shows_in_every_backends_context(tmp_path):
    db = tmp_path / "history.sqlite"
    rng = np.random.default_rng(3)
    for i in range(10):
        slow = 1.8 if i >= 5 else 1.0  # the whole machine, every backend
        record(db, None, f"2026-04-{i + 1:02d}T10:00:00+00:00",
               {s: t * slow * np.exp(rng.normal(0, 0.03)) for s, t in (("a", 1e-3), ("b", 2e-3), ("c", 4e-4))},
               solvers=("a", "b", "c"))
    found = changes.changes(history.trend(db))
    assert sorted(found.solver) == ["a", "b", "c"] and set(found.first_run) == {6}
    assert (found.machine_series == 2).all() and found.machine_ratio.between(1.6, 2.0).all()


def record(db, machine, date, times, solvers=("a", "b"), packages=None):
    results = store.results_frame([{"episode_id": f"{machine}{date}{s}", "scenario": "fig7", "variant": "",
                                    "solver": s, "status": "converged", "converged": True, "steps": 30,
                                    "succeeded": True, "success_rate": 1.0, "solve_time_median_s": times[s],
                                    "solve_time_median_low_s": times[s] * 0.98,
                                    "solve_time_median_high_s": times[s] * 1.02} for s in solvers])
    meta = {"date": date, "git": {"commit": f"{date[8:10]}" * 5, "dirty": False},
            "machine": {"cpu": "CPU X", "cores": 2, "python": "3.11.7"} | ({"name": machine} if machine else {}),
            "packages": packages or {"casadi": "3.8.2"}}
    history.record(db, results, meta)


@pytest.fixture()
def slowed_history(tmp_path):
    """Ten runs on one machine, b twice as slow from the seventh; three on a second machine description."""
    db = tmp_path / "history.sqlite"
    rng = np.random.default_rng(7)
    for i in range(10):
        record(db, None, f"2026-03-{i + 1:02d}T10:00:00+00:00",
               {"a": 1e-3 * np.exp(rng.normal(0, 0.03)),
                "b": 2e-3 * np.exp(rng.normal(0, 0.03)) * (2 if i >= 6 else 1)},
               packages={"casadi": "3.8.2" if i < 3 else "3.8.3"})
    for i in range(3):
        record(db, "laptop", f"2026-03-{i + 2:02d}T12:00:00+00:00", {"a": 5e-4, "b": 9e-4})
    return db


def test_two_machine_descriptions_are_two_series(slowed_history):
    df = changes.series(history.trend(slowed_history))
    assert set(df.machine) == {"CPU X (2 cores)", "laptop"}
    assert df.groupby(changes.SERIES).ngroups == 4
    laptop = df[df.machine == "laptop"]
    assert laptop.position.tolist() == [1, 1, 2, 2, 3, 3]  # numbered within their own series, interleaved dates


def test_history_changes_lists_the_slowed_series_only(slowed_history, capsys):
    assert main(["history", "--db", str(slowed_history), "--changes", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    keys = ("scenario", "solver", "variant", "machine", "metric", "first_run")
    assert [tuple(c[k] for k in keys) for c in got] == [
        ("fig7", "b", "", "CPU X (2 cores)", "step_time", 7)]
    assert 1.9 < got[0]["ratio"] < 2.1
    assert got[0]["machine_series"] == 1 and 0.95 < got[0]["machine_ratio"] < 1.05  # a stayed as it was
    assert main(["history", "--db", str(slowed_history), "--changes"]) == 0
    table = capsys.readouterr().out
    assert "fig7 b @ CPU X (2 cores)" in table and "7 (2026-03-07" in table and "0606060606"[:7] in table


def test_history_refuses_json_without_changes(slowed_history, capsys):
    assert main(["history", "--db", str(slowed_history), "--json"]) == 2
    assert capsys.readouterr().err.strip().endswith("json: only with --changes")


def test_the_site_shows_every_series_its_changes_and_environment(slowed_history, tmp_path, capsys):
    site = tmp_path / "site"
    assert main(["site", str(site), "--db", str(slowed_history)]) == 0
    assert "(4 series pages)" in capsys.readouterr().out
    index = (site / "index.html").read_text()
    assert index.count('class="spark"') == 4 and index.count('stroke="#c62828"') == 1  # one shift, one tick
    assert "Machine: CPU X (2 cores)" in index and "Machine: laptop" in index and "4 series," in index
    assert "casadi 3.8.2 / 3.8.3" in index  # the versions a machine's runs used
    pages = sorted((site / sitelib.SERIES_DIR).glob("*.html"))
    assert len(pages) == 4
    for href in {h.split('"')[0] for h in index.split('href="')[1:]}:
        assert (site / href).is_file(), href  # every link of the index resolves inside the folder
    slowed = next(p for p in pages if p.name.startswith("fig7_b_CPU_X"))
    text = slowed.read_text()
    assert "1 change point" in text and "casadi 3.8.2 -&gt; 3.8.3" in text and "<img" in text
    assert "None found" in next(p for p in pages if p.name.startswith("fig7_a_CPU_X")).read_text()
    assert folder.is_ours(site)


def test_the_site_removes_its_own_stale_pages_and_refuses_a_foreign_folder(slowed_history, tmp_path, capsys):
    site = tmp_path / "site"
    assert main(["site", str(site), "--db", str(slowed_history)]) == 0
    conn = sqlite3.connect(slowed_history)
    conn.execute("DELETE FROM summaries WHERE solver = 'a'")
    conn.commit()
    conn.close()
    assert main(["site", str(site), "--db", str(slowed_history)]) == 0
    assert len(list((site / sitelib.SERIES_DIR).glob("*.html"))) == 2
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep")
    capsys.readouterr()
    assert main(["site", str(other), "--db", str(slowed_history)]) == 2
    assert "mine.txt" in capsys.readouterr().err and (other / "mine.txt").read_text() == "keep"
    assert not (other / "index.html").exists()


def test_the_median_interval_covers_the_median():
    rng = np.random.default_rng(2)
    hits = 0
    for _ in range(1000):
        lo, hi = median_interval(rng.exponential(size=40))
        hits += lo <= np.log(2) <= hi
    assert hits >= 940
    assert median_interval(np.array([3.0, 1.0, 2.0])) == (1.0, 3.0)  # too few for 95 %: the range
    assert all(np.isnan(median_interval(np.array([]))))


def test_compare_states_the_smallest_slowdown_it_could_have_seen():
    assert compare.detectable(1.0, 0.9, 0.10) == pytest.approx(1.1 / 0.9 - 1)
    speed = pd.DataFrame({"solver": ["x", "x", "y"], "detectable": [0.2, 0.4, 0.15]})
    got = compare.detectable_by_backend(speed)
    assert got.detectable.tolist() == [pytest.approx(0.3), 0.15] and got.pairs.tolist() == [2, 1]


def test_the_site_and_the_search_agree_on_what_a_series_is():
    assert tuple(changes.SERIES) == sitelib.SERIES
