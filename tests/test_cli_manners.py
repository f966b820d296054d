"""A polite tool: version, help for everything, progress fit for terminals and logs, a truthful summary."""

import argparse
import textwrap

import pandas as pd
import pytest

from mpcbench.bench import api, cli
from mpcbench.bench.define.grid import GridError, load
from mpcbench.bench.execute.progress import Progress

GRID = textwrap.dedent("""\
    solvers = ["rti-osqp"]
    [[scenario]]
    name = "short"
    base = "fig7"
    max_steps = 3
    [scenario.grid]
    horizon = [10, 11, 12]
""")


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out.startswith("mpcbench ")


def test_every_command_and_option_has_help():
    ap = cli.parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    listed = {c.dest for c in sub._choices_actions}
    assert listed == set(sub.choices) == {"run", "paper", "agree", "report", "compare", "history", "site",
                                                         "solvers", "scenarios"}
    assert all(c.help for c in sub._choices_actions)
    for name, p in sub.choices.items():
        for action in p._actions:
            assert action.help, (name, action.dest)
        assert "(default:" in p.format_help() or name in ("solvers", "scenarios", "report"), name


def _run(tmp_path, capsys, *flags):
    grid = tmp_path / "g.toml"
    grid.write_text(GRID)
    code = cli.main(["run", str(grid), "--out", str(tmp_path / "out"), "--no-history", "--jobs", "1", *flags])
    out, err = capsys.readouterr()
    assert code == 0, err
    return out, err


def test_progress_in_a_log_is_plain_lines(tmp_path, capsys):
    out, err = _run(tmp_path, capsys)
    assert "\r" not in err and "[3/3] 100%" in err
    assert "short[horizon=10]" not in err  # per-episode lines only with -v
    assert out.startswith("wrote ")


def test_verbose_progress_is_one_line_per_episode(tmp_path, capsys):
    _, err = _run(tmp_path, capsys, "-v")
    lines = [ln for ln in err.splitlines() if ln.startswith("[")]
    assert len(lines) == 3 and all("rti-osqp max_steps" in ln for ln in lines)


def test_quiet_prints_no_progress(tmp_path, capsys):
    out, err = _run(tmp_path, capsys, "--quiet")
    assert err == "" and out.count("\n") == 1


def test_progress_lines_every_tenth():
    class Sink:
        def __init__(self):
            self.text = ""

        def write(self, s):
            self.text += s

        def flush(self):
            pass

        def isatty(self):
            return False

    sink = Sink()
    p = Progress(100, 0, "lines", sink)  # type: ignore[arg-type]
    for _ in range(100):
        p.finished({"status": "converged", "failed": False})
    assert sink.text.count("\n") == 10


def test_the_summary_counts_every_status_once():
    results = pd.DataFrame({
        "solver": ["a", "a", "a", "b"], "status": ["converged", "stuck", "crashed", "converged"],
        "failed": [False, False, True, False], "solve_time_median_s": [1e-3, 2e-3, None, 3e-3],
        "episode_id": list("wxyz")})
    lines = api.summary_table(results).splitlines()
    assert lines[0].split() == ["backend", "episodes", "converged", "stuck", "crashed", "failed", "median", "step",
                                "[ms]"]
    assert lines[1].split() == ["a", "3", "1", "1", "1", "1", "1.5"]
    assert lines[2].split() == ["b", "1", "1", "0", "0", "0", "3"]
    assert "solver" not in api.summary_table(results)  # no stray pandas index name


def test_a_builtin_name_needs_replace(tmp_path):
    grid = tmp_path / "g.toml"
    grid.write_text('[[scenario]]\nname = "fig7"\nbase = "fig7"\nhorizon = 12\n')
    with pytest.raises(GridError, match="a built-in scenario has this name"):
        load(grid)
    grid.write_text('[[scenario]]\nname = "fig7"\nreplace = true\nbase = "fig7"\nhorizon = 12\n')
    assert load(grid).scenarios[0].problem.horizon == 12


def test_base_may_name_an_earlier_scenario(tmp_path):
    grid = tmp_path / "g.toml"
    grid.write_text('[[scenario]]\nname = "a"\nbase = "fig7"\nhorizon = 12\n'
                    '[[scenario]]\nname = "b"\nbase = "a"\nmax_steps = 7\n')
    a, b = load(grid).scenarios
    assert b.problem.horizon == 12 and b.max_steps == 7 and a.max_steps == 100
    grid.write_text('[[scenario]]\nname = "b"\nbase = "later"\n[[scenario]]\nname = "later"\nbase = "fig7"\n')
    with pytest.raises(GridError, match="base = 'later': no scenario of that name earlier"):
        load(grid)
