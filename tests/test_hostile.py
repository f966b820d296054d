"""A careless or hostile user: bad names, folders, files and flags; kills, locks, corrupt parts.

Every refusal is one line on stderr, exit status 2, nothing written; a run cut short loses
nothing and resumes.
"""

import hashlib
import json
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import pytest

from mpcbench.bench.cli import main
from mpcbench.bench.record import folder, store
from mpcbench.bench.record.ids import id_strings

ROOT = Path(__file__).resolve().parent.parent
SMALL = textwrap.dedent("""\
    solvers = ["rti-osqp"]
    [[scenario]]
    name = "short"
    base = "fig7"
    max_steps = 4
    [scenario.grid]
    horizon = [10, 12]
""")  # 2 episodes of 4 steps: a run of about a second


def _cli(capsys, *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def _refused(capsys, *args: str, match: str = "") -> str:
    code, _, err = _cli(capsys, *args)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, (code, err)
    assert len(lines) == 1 and lines[0].startswith("mpcbench: error: "), err
    assert "Traceback" not in err
    assert match in lines[0], lines[0]
    return lines[0]


def _grid(tmp_path: Path, text: str, name: str = "g.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def _snapshot(path: Path) -> dict[str, str]:
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


# SMALL's episodes in one batch however slowly they run (a loaded machine took over the 2 s after
# which a batch is written, and the tests that damage "the" batch found two)
ONE_BATCH = "256,600"


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("small")
    grid = _grid(base, SMALL)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MPCBENCH_BATCH", ONE_BATCH)
        assert main(["run", grid, "--out", str(base / "run"), "--quiet", "--no-history", "--jobs", "1"]) == 0
    return base


# -- 1. names become paths ------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["../../x", "/tmp/abs-name", "a/b", "x" * 5000, ".hidden", "a b", "é"])
def test_scenario_names_that_would_be_paths_are_refused(tmp_path, capsys, name):
    grid = _grid(tmp_path, f'[[scenario]]\nname = {json.dumps(name)}\nbase = "fig7"\n')
    line = _refused(capsys, "run", grid, "--out", str(tmp_path / "out"), "--no-history", match="name = ")
    assert len(line) < 300
    assert not (tmp_path / "out").exists() and not Path("/tmp/abs-name-trajectory.png").exists()


@pytest.mark.parametrize("name", ["../g", "g/h", "y" * 300])
def test_generator_names_that_would_be_paths_are_refused(tmp_path, capsys, name):
    grid = _grid(tmp_path, f'[[generator]]\nkind = "random-poses"\nname = {json.dumps(name)}\ncount = 2\n')
    _refused(capsys, "run", grid, "--out", str(tmp_path / "out"), "--no-history", match="name = ")
    assert not (tmp_path / "out").exists()


# -- 2. overwrite deletes only what mpcbench wrote -------------------------------------------------
def test_overwrite_refuses_a_folder_with_the_users_files(small_run, tmp_path, capsys):
    out = tmp_path / "run"
    subprocess.run(["cp", "-r", str(small_run / "run"), str(out)], check=True)
    (out / "measurements.parquet").write_bytes(b"mine")
    (out / "figures" / "my-plot.png").write_bytes(b"mine too")
    before = _snapshot(out)
    grid = _grid(tmp_path, SMALL)
    _refused(capsys, "run", grid, "--out", str(out), "--overwrite", "--no-history",
             match="figures/my-plot.png")
    assert _snapshot(out) == before
    (out / "figures" / "my-plot.png").unlink()
    _refused(capsys, "run", grid, "--out", str(out), "--overwrite", "--no-history", match="measurements.parquet")
    (out / "measurements.parquet").unlink()
    assert _cli(capsys, "run", grid, "--out", str(out), "--overwrite", "--no-history", "--quiet")[0] == 0


def test_a_fresh_run_refuses_a_folder_that_is_not_mpcbenchs(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    _refused(capsys, "run", _grid(tmp_path, SMALL), "--out", str(out), "--no-history", match="notes.txt")
    _refused(capsys, "run", _grid(tmp_path, SMALL), "--out", str(out), "--overwrite", "--no-history",
             match="notes.txt")
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_an_empty_out_is_bad_input(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "keep.parquet").write_bytes(b"x")
    _refused(capsys, "run", "--scenarios", "fig7", "--out", "", "--overwrite", "--no-history", match="out = ''")
    _refused(capsys, "run", "--scenarios", "fig7", "--out", "   ", "--no-history", match="out = ")
    assert [p.name for p in tmp_path.iterdir()] == ["keep.parquet"]


def test_overwrite_clears_its_own_run_and_the_compare_inside(small_run, tmp_path, capsys):
    out = tmp_path / "run"
    subprocess.run(["cp", "-r", str(small_run / "run"), str(out)], check=True)
    assert _cli(capsys, "compare", str(out), str(out), "--out", str(out / "compare"))[0] == 0
    assert not folder.foreign(out)
    assert _cli(capsys, "run", _grid(tmp_path, SMALL), "--out", str(out), "--overwrite", "--no-history",
                "--quiet")[0] == 0
    assert not (out / "compare").exists() and (out / "report.html").is_file()


@pytest.mark.slow  # two runs, two compares and their reports: 9 s
def test_relative_folders_twice_over_like_make_guard(small_run, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    grid = _grid(tmp_path, SMALL)
    for _ in range(2):
        assert _cli(capsys, "run", grid, "--out", "runs/ci", "--overwrite", "--no-history", "--quiet")[0] == 0
        assert _cli(capsys, "compare", str(small_run / "run"), "runs/ci", "--out", "runs/ci/compare",
                    "--no-fail-on-speed")[0] == 0  # a loaded machine may be slower: not the point here
        assert not folder.foreign(Path("runs/ci")), folder.foreign(Path("runs/ci"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.toml", "runs"]


def test_legacy_run_folders_are_recognised(tmp_path, capsys):
    out = tmp_path / "ci"
    subprocess.run(["cp", "-r", str(ROOT / "baselines" / "ci"), str(out)], check=True)
    assert not (out / folder.MANIFEST).exists() and not folder.foreign(out)
    (out / "extra.csv").write_text("1")
    assert folder.foreign(out) == ["extra.csv"]


# -- 3. resume judges completeness from the parts ----------------------------------------------------
@pytest.fixture(scope="module")
def unconsolidated(tmp_path_factory) -> Path:
    """SMALL's folder as it is once its episodes are stored, killed before the first table is written.

    (A consolidated folder is not that: consolidation moves the batches' steps into steps.parquet.)
    """
    base = tmp_path_factory.mktemp("unconsolidated")
    grid = _grid(base, SMALL)
    script = textwrap.dedent("""
        import os, signal, sys
        real = os.replace
        def dying(a, b):
            if os.path.basename(b) == "results.parquet":
                os.kill(os.getpid(), signal.SIGKILL)
            return real(a, b)
        os.replace = dying
        from mpcbench.bench.cli import main
        sys.exit(main(sys.argv[1:]))
    """)
    res = subprocess.run([sys.executable, "-c", script, "run", grid, "--out", str(base / "run"), "--quiet",
                          "--no-history", "--jobs", "1"], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env=os.environ | {"MPCBENCH_BATCH": ONE_BATCH})
    assert res.returncode == -signal.SIGKILL, res.stderr
    assert len(list((base / "run" / "parts").glob("*.steps.parquet"))) == 1
    return base / "run"


def _before_consolidation(unconsolidated: Path, dst: Path) -> Path:
    """A folder as it is when the last episode's batch is written, before consolidation."""
    dst.mkdir()
    subprocess.run(["cp", "-r", str(unconsolidated / "parts"), str(unconsolidated / "grid.json"), str(dst)],
                   check=True)
    return dst


# consolidated steps spread over several files: a row group of 2 steps, one a file (8 steps: 4 files)
SPLIT = "import mpcbench.bench.record.store as s; s.ROW_GROUP = 2; s.STEP_FILE_GROUPS = 1\n"


def _count_replaces(out: Path, grid: str, prefix: str = "") -> int:
    """How many atomic file moves a --resume that only consolidates makes (the kill points)."""
    script = prefix + textwrap.dedent(f"""
        import os, sys
        calls = 0
        real = os.replace
        def counting(a, b):
            global calls
            calls += 1
            return real(a, b)
        os.replace = counting
        from mpcbench.bench.cli import main
        code = main(["run", {grid!r}, "--out", {str(out)!r}, "--resume", "--quiet", "--no-history"])
        print(calls)
        sys.exit(code)
    """)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    return int(res.stdout.strip().splitlines()[-1])


KILL = textwrap.dedent("""
    import os, signal, sys
    calls, at = 0, int(sys.argv[1])
    real = os.replace
    def dying(a, b):
        global calls
        calls += 1
        if calls == at:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(a, b)
    os.replace = dying
    from mpcbench.bench.cli import main
    sys.exit(main(sys.argv[2:]))
""")


@pytest.mark.slow
@pytest.mark.parametrize("prefix", ["", SPLIT], ids=["one steps file", "steps split"])
def test_a_kill_at_every_point_of_consolidation_is_recovered_by_resume(small_run, unconsolidated, tmp_path,
                                                                      capsys, prefix, monkeypatch):
    if prefix:  # the resumes here split their steps too, reading what the killed one left as they do
        monkeypatch.setattr(store, "ROW_GROUP", 2)
        monkeypatch.setattr(store, "STEP_FILE_GROUPS", 1)
    grid = _grid(tmp_path, SMALL)
    points = _count_replaces(_before_consolidation(unconsolidated, tmp_path / "count"), grid, prefix)
    assert points >= 6  # results, steps, run.json, manifest updates ...
    if prefix:  # and each further steps file (8 steps in 4 files: 3 moved aside as steps.parquet fills)
        assert points == _count_replaces(_before_consolidation(unconsolidated, tmp_path / "one"), grid) + 3
    want = pd.read_parquet(small_run / "run" / "results.parquet")
    for at in range(1, points + 1):
        out = _before_consolidation(unconsolidated, tmp_path / f"k{at}")
        res = subprocess.run([sys.executable, "-c", prefix + KILL, str(at), "run", grid, "--out", str(out),
                              "--resume", "--quiet", "--no-history"], cwd=ROOT, capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == -signal.SIGKILL, (at, res.returncode, res.stderr)
        code, _, err = _cli(capsys, "run", grid, "--out", str(out), "--resume", "--quiet", "--no-history")
        assert code == 0, (at, err)
        assert "nothing to do" not in err, at  # the tables were not complete: they are written again
        got = pd.read_parquet(out / "results.parquet")
        assert sorted(got.episode_id) == sorted(want.episode_id), at
        assert len(store.load_run(out).steps) == want.steps.sum(), at
        assert store.stray_steps(out) == [] and folder.foreign(out) == [], at
        assert (len(store.step_files(out)) > 1) == bool(prefix), at
        assert (out / "report.html").is_file() and json.loads((out / "run.json").read_text())["episodes"] == 2
        code, _, err = _cli(capsys, "run", grid, "--out", str(out), "--resume", "--quiet", "--no-history")
        assert code == 0 and "nothing to do" in err, at  # now sealed
    if prefix:  # the seal covers the further steps files: one lost, its batches run again (as steps.parquet)
        store.step_files(out)[0].unlink()
        code, _, err = _cli(capsys, "run", grid, "--out", str(out), "--resume", "--quiet", "--no-history")
        assert code == 0 and "nothing to do" not in err and len(store.load_run(out).steps) == want.steps.sum()


@pytest.mark.parametrize("damage", ["truncate-results", "drop-steps", "drop-meta", "short-results"])
def test_resume_rewrites_tables_that_do_not_match_the_parts(small_run, tmp_path, capsys, damage):
    out = tmp_path / "run"
    subprocess.run(["cp", "-r", str(small_run / "run"), str(out)], check=True)
    grid = _grid(tmp_path, SMALL)
    if damage == "truncate-results":
        data = (out / "results.parquet").read_bytes()
        (out / "results.parquet").write_bytes(data[: len(data) // 2])
    elif damage == "drop-steps":
        shutil.rmtree(out / "steps.parquet")
    elif damage == "drop-meta":
        (out / "run.json").unlink()
    else:
        df = pd.read_parquet(out / "results.parquet")
        df.head(1).to_parquet(out / "results.parquet")
    code, _, err = _cli(capsys, "run", grid, "--out", str(out), "--resume", "--quiet", "--no-history")
    assert code == 0 and "nothing to do" not in err
    assert len(store.load_run(out).results) == 2


# -- 4. one run per folder ------------------------------------------------------------------------
def test_a_second_run_on_a_locked_folder_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    with folder.lock(out):
        _refused(capsys, "run", _grid(tmp_path, SMALL), "--out", str(out), "--no-history",
                 match="another mpcbench run")
    assert sorted(p.name for p in out.iterdir()) == [folder.MANIFEST, folder.LOCK]


def test_a_lock_left_by_a_killed_run_does_not_block(tmp_path, capsys):
    out = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import time
        from pathlib import Path
        from mpcbench.bench.record import folder
        with folder.lock(Path({str(out)!r})):
            print("held", flush=True)
            time.sleep(600)
    """)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        _refused(capsys, "run", _grid(tmp_path, SMALL), "--out", str(out), "--no-history",
                 match=f"pid {holder.pid}")
    finally:
        holder.kill()
        holder.wait()
    assert _cli(capsys, "run", _grid(tmp_path, SMALL), "--out", str(out), "--no-history", "--quiet")[0] == 0


def test_two_grids_on_one_folder_one_after_the_other(tmp_path, capsys):
    out = tmp_path / "run"
    assert _cli(capsys, "run", _grid(tmp_path, SMALL), "--out", str(out), "--no-history", "--quiet")[0] == 0
    other = _grid(tmp_path, SMALL.replace("[10, 12]", "[11]"), "other.toml")
    _refused(capsys, "run", other, "--out", str(out), "--resume", "--no-history", match="different grid")


# -- 5. the worker pool ---------------------------------------------------------------------------------
def test_a_worker_that_died_idle_is_replaced():
    from mpcbench.bench.define.scenarios import builtin
    from mpcbench.bench.execute.jobs import expand
    from mpcbench.bench.execute.pool import LocalPool

    spec = expand([builtin("fig7")[0].with_(max_steps=2)], ["rti-osqp"])[0]
    pool = LocalPool(1, 60.0)
    slot = pool._spawn()
    os.kill(slot.process.pid, signal.SIGKILL)
    slot.process.join(5)
    slot = pool._hand(slot, spec)
    assert slot.process.is_alive()
    row, steps = slot.conn.recv()
    assert row["status"] == "max_steps" and len(steps) == 2
    pool._retire(slot, kill=True)


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


HANG = textwrap.dedent("""
    import sys
    from mpcbench.solvers import registry
    registry.register("test-hang", registry.BackendSpec("tests.helpers:HangingBackend"))
    from mpcbench.bench.cli import main
    sys.exit(main(sys.argv[1:]))
""")


@pytest.mark.slow
@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM])
def test_workers_die_with_mpcbench(tmp_path, how):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", HANG, "run", "--scenarios", "fig7,fig6", "--solvers",
                             "test-hang", "--out", str(out), "--jobs", "2", "--no-history", "--quiet"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while len(_children(proc.pid)) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    workers = _children(proc.pid)
    assert len(workers) >= 2
    time.sleep(1.0)  # let the workers take their (hanging) episodes
    proc.send_signal(how)
    proc.wait(60)
    deadline = time.monotonic() + 20
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "workers outlived mpcbench"
    if how == signal.SIGTERM:
        err = proc.stderr.read()
        assert proc.returncode == 130 and "interrupted" in err, err
        assert (out / "grid.json").is_file()  # resumable


# -- 6. corrupt folders recover --------------------------------------------------------------------
@pytest.mark.parametrize("damage", ["results", "steps", "short-steps", "merged-steps"])
def test_corrupt_parts_and_grid_json_are_named_and_rerun(small_run, unconsolidated, tmp_path, capsys, damage):
    out = tmp_path / "run"
    # a batch's own steps file exists until consolidation moves its steps into steps.parquet
    source = small_run / "run" if damage == "merged-steps" else unconsolidated
    subprocess.run(["cp", "-r", str(source), str(out)], check=True)
    [name] = store.batch_names(out)  # the two episodes were written as one batch
    results_file = out / "parts" / f"{name}.results.parquet"
    steps_file = out / "parts" / f"{name}.steps.parquet"
    if damage == "results":
        results_file.write_bytes(results_file.read_bytes()[:40])
        named = results_file.name
    elif damage == "steps":
        steps_file.write_bytes(b"garbage, not parquet")
        named = steps_file.name
    elif damage == "short-steps":  # a whole parquet file, one episode's steps short
        table = pd.read_parquet(steps_file)
        table.iloc[:-1].to_parquet(steps_file)
        named = steps_file.name
    else:  # the only copy of the batch's steps, in the consolidated steps.parquet
        assert not steps_file.exists()
        for part in store.step_files(out):
            part.write_bytes(b"garbage, not parquet")
        named = f"{steps_file.name}: missing, and steps.parquet does not hold its steps"
    (out / "grid.json").write_text("{not json")
    code, _, err = _cli(capsys, "run", _grid(tmp_path, SMALL), "--out", str(out), "--resume", "--no-history",
                        "--quiet")
    assert code == 0, err
    assert named in err and "run again" in err
    assert len(store.load_run(out).results) == 2
    assert json.loads((out / "grid.json").read_text())["episodes"] == 2
    assert not results_file.exists()  # the broken batch is gone, its episodes in a new one


def _held(out: Path) -> set[str]:
    """The episodes whose batch is stored whole."""
    if not (out / "grid.json").is_file():
        return set()
    return set(id_strings(store.done_ids(store.batches(out)[0])))


@pytest.mark.slow
def test_batches_survive_a_kill_at_every_write_with_every_episode_once(tmp_path, capsys):
    """kill -9 at each atomic move of a run written in batches of 2, then --resume."""
    grid = _grid(tmp_path, SMALL.replace("[10, 12]", "[10, 11, 12, 13, 14, 15]"))
    env = os.environ | {"MPCBENCH_BATCH": "2,60"}
    at = 1
    while True:
        out = tmp_path / f"k{at}"
        res = subprocess.run([sys.executable, "-c", KILL, str(at), "run", grid, "--out", str(out), "--quiet",
                              "--no-history", "--jobs", "1"], cwd=ROOT, capture_output=True, text=True,
                             timeout=300, env=env)
        if res.returncode == 0:  # past the last write: the run completed
            break
        assert res.returncode == -signal.SIGKILL, (at, res.returncode, res.stderr)
        held = _held(out)
        again = "--resume" if (out / "grid.json").is_file() else "--overwrite"
        code, _, err = _cli(capsys, "run", grid, "--out", str(out), again, "--quiet", "--no-history",
                            "--jobs", "1")
        assert code == 0, (at, err)
        got = pd.read_parquet(out / "results.parquet")
        assert len(got) == 6 and got.episode_id.is_unique, at  # every episode exactly once
        steps = pd.read_parquet(out / "steps.parquet", columns=["episode_id", "step"])
        assert not steps.duplicated().any() and len(steps) == got.steps.sum(), at
        assert set(held) <= set(got.episode_id), at  # nothing stored before the kill was lost
        at += 1
    assert at >= 6  # batches (steps then results file, three times) and the tables were all kill points


# -- 7. bad input: one line, exit 2, nothing written ------------------------------------------------
BAD_GRIDS = {
    "binary": b"\x00\xff\xfe\x00garbage",
    "latin-1": "solvers = ['ipopt-ms']\n# caf\xe9\n".encode("latin-1"),
    "nested": ("a = " + "[" * 5000 + "]" * 5000 + "\n").encode(),
    "region-strings": b'[[generator]]\nkind = "random-poses"\nregion = ["a", "b", "c", "d"]\n',
    "min-distance-string": b'[[generator]]\nkind = "random-poses"\nmin_distance = "far"\n',
    "seed-string": b'[[scenario]]\nname = "s"\nbase = "fig7"\nseed = "abc"\n',
    "seed-float": b'[[scenario]]\nname = "s"\nbase = "fig7"\nseed = 1.5\n',
    "generator-seed-float": b'[[generator]]\nkind = "random-poses"\nseed = 1.5\n',
    "start-strings": b'[[scenario]]\nname = "s"\nbase = "fig7"\nstart = ["a", "b", "c"]\n',
    "description-number": b'[[scenario]]\nname = "s"\nbase = "fig7"\ndescription = 3\n',
    "tol-inf": b'[[scenario]]\nname = "s"\nbase = "fig7"\ntol = inf\n',
    "count-bomb": b'[[generator]]\nkind = "random-poses"\ncount = 10000000\n',
    "axes-bomb": ("[grid]\n" + "".join(f"{k} = [{', '.join(str(v) for v in range(1, 21))}]\n"
                                       for k in ("horizon", "max_steps", "stuck_window", "seed", "dt", "tol"))
                  + 'scenarios = ["fig7"]\n').encode(),
}


@pytest.mark.parametrize("case", sorted(BAD_GRIDS))
def test_bad_grid_files(tmp_path, capsys, case):
    path = tmp_path / "g.toml"
    path.write_bytes(BAD_GRIDS[case])
    t0 = time.monotonic()
    _refused(capsys, "run", str(path), "--out", str(tmp_path / "out"), "--no-history")
    assert time.monotonic() - t0 < 30  # refused before expanding, not after
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("flags", "match"), [
    (["--scenarios", "fig7", "--solvers", ""], "solvers = ''"),
    (["--scenarios", "fig7", "--solvers", " , "], "solvers = "),
    (["--scenarios", "", "--solvers", "rti-osqp"], "scenarios = ''"),
    (["--scenarios", "fig7", "--episode-timeout", "nan"], "episode-timeout = nan"),
    (["--scenarios", "fig7", "--episode-timeout", "inf"], "episode-timeout = inf"),
    (["--scenarios", "fig7", "--episode-timeout", "-1"], "episode-timeout = -1"),
    (["--scenarios", "fig7", "--jobs", "0"], "jobs = 0"),
    (["--scenarios", "fig7", "--max-episodes", "0"], "max-episodes = 0"),
    (["--scenarios", "fig7,fig6", "--solvers", "rti-osqp", "--max-episodes", "1"], "more than --max-episodes 1"),
])
def test_bad_flags(tmp_path, capsys, flags, match):
    _refused(capsys, "run", "--out", str(tmp_path / "out"), "--no-history", *flags, match=match)
    assert not (tmp_path / "out").exists()


def test_bad_out_folders(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    _refused(capsys, "run", "--scenarios", "fig7", "--out", str(tmp_path / "file"), "--no-history",
             match="not a folder")
    _refused(capsys, "run", "--scenarios", "fig7", "--out", str(tmp_path / "file" / "below"), "--no-history",
             match="is not a folder")
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    _refused(capsys, "run", "--scenarios", "fig7", "--out", str(tmp_path / "loop" / "x"), "--no-history")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "loop"]


@pytest.mark.parametrize("scheduler", ["not an address",
                                       pytest.param("tcp://127.0.0.1:1", marks=pytest.mark.slow)])  # 10 s
def test_a_bad_scheduler_writes_nothing(tmp_path, capsys, scheduler):
    pytest.importorskip("distributed")
    out = tmp_path / "out"
    _refused(capsys, "run", "--scenarios", "fig7", "--out", str(out), "--executor", "dask", "--scheduler",
             scheduler, "--no-history", match="scheduler = ")
    leftovers = sorted(p.name for p in out.iterdir()) if out.exists() else []
    assert set(leftovers) <= {folder.MANIFEST, folder.LOCK}  # no grid.json: a plain rerun is not refused
    assert not (out / "grid.json").exists()


@pytest.mark.parametrize("damage", ["garbage-meta", "list-meta", "garbage-results", "wrong-results"])
def test_garbage_runs_given_to_report_and_compare(small_run, tmp_path, capsys, damage):
    out = tmp_path / "run"
    subprocess.run(["cp", "-r", str(small_run / "run"), str(out)], check=True)
    if damage == "garbage-meta":
        (out / "run.json").write_text("{nope")
    elif damage == "list-meta":
        (out / "run.json").write_text("[1, 2]")
    elif damage == "garbage-results":
        (out / "results.parquet").write_bytes(b"PAR1 not really")
    else:
        pd.DataFrame({"a": [1]}).to_parquet(out / "results.parquet")
    before = _snapshot(out)
    _refused(capsys, "report", str(out), match=f"run = '{out}'")
    _refused(capsys, "compare", str(small_run / "run"), str(out), match=f"run = '{out}'")
    assert _snapshot(out) == before


def test_compare_out_naming_a_file(small_run, tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    _refused(capsys, "compare", str(small_run / "run"), str(small_run / "run"), "--out", str(tmp_path / "f"),
             match="not a folder")
    assert (tmp_path / "f").read_text() == "x"


def test_history_on_another_programs_database_is_refused_unchanged(tmp_path, capsys):
    db = tmp_path / "other.sqlite"
    conn = sqlite3.connect(db)
    conn.execute("CREATE TABLE songs (title TEXT)")
    conn.commit()
    conn.close()
    before = db.read_bytes()
    _refused(capsys, "history", "--db", str(db), match="not mpcbench's")
    assert db.read_bytes() == before
    grid = _grid(tmp_path, SMALL)
    _refused(capsys, "run", grid, "--out", str(tmp_path / "r"), "--history", str(db), "--quiet",
             match="not mpcbench's")  # up front: nothing run, nothing written
    assert db.read_bytes() == before and not (tmp_path / "r").exists()
    _refused(capsys, "paper", "--out", str(tmp_path / "p"), "--history", str(db), match="not mpcbench's")
    assert not (tmp_path / "p").exists()
    empty = tmp_path / "empty.sqlite"
    empty.write_bytes(b"")
    _refused(capsys, "history", "--db", str(empty), match="no recorded run")
    assert empty.read_bytes() == b""


def _tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


@pytest.mark.slow
def test_a_full_disk_mid_run_is_one_line_and_resumable(tmp_path, capsys):
    disk = tmp_path / "disk"
    if not _tmpfs(disk, "300k"):
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        grid = _grid(tmp_path, SMALL.replace("[10, 12]", "[10, 11, 12, 13, 14, 15, 16, 17]")
                     .replace("max_steps = 4", "max_steps = 40"))
        out = disk / "run"
        code, _, err = _cli(capsys, "run", grid, "--out", str(out), "--no-history", "--quiet", "--jobs", "1")
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2 and "Traceback" not in err, err
        assert lines[-1].startswith("mpcbench: error: ") and "No space left" in lines[-1]
        done = _held(out)
        subprocess.run(["mount", "-o", "remount,size=20m", str(disk)], check=True)
        code, _, err = _cli(capsys, "run", grid, "--out", str(out), "--no-history", "--quiet", "--resume")
        assert code == 0, err
        results = store.load_run(out).results
        assert len(results) == 8 and done <= set(results.episode_id)  # what was stored is kept
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def test_a_read_only_out_is_one_line(tmp_path, capsys):
    disk = tmp_path / "ro"
    if not _tmpfs(disk, "1m"):
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        _refused(capsys, "run", "--scenarios", "fig7", "--out", str(disk / "run"), "--no-history",
                 match="not writable")
        _refused(capsys, "compare", str(ROOT / "baselines" / "ci"), str(ROOT / "baselines" / "ci"), "--out",
                 str(disk / "c"), match="not writable")
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


HOSTILE = ["iterations", "bytes", "extra", "text", "cost"]


def test_a_backends_unstorable_values_crash_its_episodes_only(tmp_path, capsys):
    """Values no table can hold (2**70 iterations, bytes, a harness column in `extra`, text, complex).

    They crash that backend's episodes in the worker; every other episode is stored, and --resume
    finds the grid complete.
    """
    from mpcbench.solvers import registry
    from mpcbench.solvers.registry import BackendSpec

    names = [f"test-hostile-{how}" for how in HOSTILE]
    for name in names:
        registry.register(name, BackendSpec("tests.helpers:HostileValuesBackend"))
    grid = tmp_path / "g.toml"
    grid.write_text(f'solvers = {json.dumps([*names, "null"])}\n[[scenario]]\nname = "short"\nbase = "fig7"\n'
                    'max_steps = 3\n[scenario.grid]\nhorizon = [10, 12]\n')
    out = tmp_path / "run"
    try:
        argv = ["run", str(grid), "--out", str(out), "--quiet", "--no-history", "--quality", "off"]
        assert main(argv) == 0
        capsys.readouterr()
        assert main([*argv, "--resume"]) == 0
        assert "nothing to do: all 12 episodes" in capsys.readouterr().err
    finally:
        for name in names:
            registry.unregister(name)
    r = pd.read_parquet(out / "results.parquet").set_index(["solver", "variant"]).sort_index()
    assert len(r) == 12 and (r.loc["null"].status == "max_steps").all()
    why = {how: r.loc[f"test-hostile-{how}"] for how in HOSTILE}
    for how, rows in why.items():
        assert (rows.status == "crashed").all(), (how, list(rows.message))
    big = "solver_iterations = 1180591620717411303424: outside the 64-bit integer range"
    assert all(big in m for m in why["iterations"].message)
    assert all("native_status = b'\\xff\\xfe not text': expected text" in m for m in why["bytes"].message)
    assert all("extra figure 'step'" in m and "not a route figure" in m for m in why["extra"].message)
    assert all("reported_time_s" in m for m in why["text"].message)
    assert all("plan_cost" in m for m in why["cost"].message)
    steps = pd.read_parquet(out / "steps.parquet")
    assert set(steps.solver) == {"null"} and len(steps) == 6  # the crashed episodes left no steps


def test_a_report_renders_what_there_is_and_names_what_it_could_not_draw(small_run, tmp_path, monkeypatch):
    """No episodes at all; values at the edge of a float (1e308, inf); a figure that raises: it still renders."""
    from mpcbench.bench import api
    from mpcbench.reports import plots

    empty = api.run([], ["null"], out=tmp_path / "empty")
    assert empty.results.empty
    md = (tmp_path / "empty" / "report.md").read_text()
    assert "No episodes: this run holds no results" in md and (tmp_path / "empty" / "report.html").is_file()

    run = api.load(small_run / "run")
    results = run.results.copy()
    results["closed_loop_cost"], results["solve_time_median_s"] = 1e308, float("inf")
    steps = run.steps.copy()
    steps["solve_time_s"] = 1e308

    def broken(*args, **kwargs):
        raise ValueError("Data cannot be log-scaled")

    monkeypatch.setattr(plots, "solve_times", broken)
    api.report(results, steps, tmp_path / "edge", meta=run.meta)
    md = (tmp_path / "edge" / "report.md").read_text()
    assert "## Solve time per step" in md
    assert "could not be drawn from this run's values (ValueError: Data cannot be log-scaled)" in md
    assert "## Scoreboard" in md and "## Accuracy" in md and "## Run" in md  # the rest stands


UNBOUNDED = {
    "horizon": ('[[scenario]]\nname = "s"\nbase = "fig7"\nhorizon = 1000000000\n',
                "horizon = 1000000000: must be a positive integer up to 1000"),
    "max_steps": ('[[scenario]]\nname = "s"\nbase = "fig7"\nmax_steps = 10000000000\n',
                  "max_steps = 10000000000: must be a positive integer up to 100000"),
    "obstacles": ('[[generator]]\nname = "g"\nkind = "obstacle-field"\nobstacles = 1000000000\n',
                  "obstacles = 1000000000: expected at most 500 obstacles"),
    "sweep": ('[[generator]]\nname = "g"\nkind = "obstacle-field"\nsweep = {obstacles = [1, 1000000000]}\n',
              "sweep.obstacles = 1000000000: expected at most 500 obstacles"),
    "wall": ('[[generator]]\nname = "g"\nkind = "narrow-gap"\nlength = 1e9\n',
             "more than the 500 a problem may have"),
    "attempts": ('[[generator]]\nname = "g"\nkind = "random-poses"\nattempts = 100000000000\n',
                 "attempts = 100000000000: expected a positive integer up to 1000000"),
}


@pytest.mark.parametrize("case", list(UNBOUNDED))
def test_every_count_is_bounded_by_what_can_be_made(tmp_path, capsys, case):
    """A count that cannot be made (10^9 obstacles, a wall of 10^9 circles, N = 10^9) is refused at load."""
    text, match = UNBOUNDED[case]
    _refused(capsys, "run", _grid(tmp_path, 'solvers = ["null"]\n' + text), "--out", str(tmp_path / "o"),
             match=match)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("path", ["/dev/zero", "/dev/urandom"])
def test_a_grid_that_is_a_device_is_refused_unread(tmp_path, capsys, path):
    _refused(capsys, "run", path, "--out", str(tmp_path / "o"), match=f"{path}: not a file")


def test_a_grid_file_too_large_is_refused_after_reading_its_limit(tmp_path, capsys):
    from mpcbench.bench.define import grid

    big = tmp_path / "big.toml"
    with big.open("wb") as f:
        f.truncate(grid.MAX_GRID_BYTES + 10)  # sparse: no disk used
    _refused(capsys, "run", str(big), "--out", str(tmp_path / "o"), match="larger than 16 MiB")


@pytest.mark.parametrize("scheduler", ["not an address",  # the unreachable one waits out the connect timeout
                                       pytest.param("tcp://127.0.0.1:9", marks=pytest.mark.slow)])
def test_an_unreachable_scheduler_is_refused_before_anything_is_written(tmp_path, capsys, scheduler):
    pytest.importorskip("distributed")
    out = tmp_path / "new"
    _refused(capsys, "run", "--scenarios", "fig7", "--solvers", "null", "--out", str(out), "--executor", "dask",
             "--scheduler", scheduler, match="cannot connect")
    assert not out.exists()  # no lock, no manifest


@pytest.mark.parametrize("field", [{"episodes": "many"}, {"episodes": -3}, {"solvers": "ipopt-ms"},
                                   {"tables": ["../../etc/passwd"]}, {"wall_time_s": "fast"}])
def test_a_run_json_with_fields_of_the_wrong_kind_is_refused_unrendered(small_run, tmp_path, capsys, field):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(small_run / "run", run)
    meta = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps(meta | field))
    before = _snapshot(run)
    key = next(iter(field))
    _refused(capsys, "report", str(run), match=f"run.json: {key}")
    assert _snapshot(run) == before


def _damage_certified(held: dict, how: str) -> str:
    (key,) = held
    if how == "garbage":
        return "{not json"
    if how == "entry":
        return json.dumps({key: "certified"})
    entry = held[key]["values"][0]
    if how == "kept":
        entry["kept"] = ["x"]
    else:  # a reference outcome of the wrong kinds
        entry["references"] = {str(i): {"status": 5, "steps": "many"} for i in entry["kept"]}
    return json.dumps(held)


@pytest.mark.parametrize("how", [pytest.param("garbage", marks=pytest.mark.slow), "entry",  # 6 s each
                                 pytest.param("kept", marks=pytest.mark.slow), "reference"])
def test_a_damaged_certified_json_is_certified_again_on_resume(tmp_path, capsys, how):
    from mpcbench.bench.execute import certify

    grid = _grid(tmp_path, 'solvers = ["null"]\n[[generator]]\nkind = "random-poses"\nname = "cp"\n'
                           "count = 1\nseed = 1\ncertify = true\n")
    out = tmp_path / "out"
    assert main(["run", grid, "--out", str(out), "--no-history", "--quiet", "--jobs", "1"]) == 0
    path = out / certify.FILE
    path.write_text(_damage_certified(json.loads(path.read_text()), how))
    for batch in [*(out / "parts").glob("*.results.parquet"), out / "results.parquet"]:  # resume has work
        batch.unlink()
    capsys.readouterr()
    assert main(["run", grid, "--out", str(out), "--no-history", "--resume", "--jobs", "1"]) == 0
    assert "certifying cp" in capsys.readouterr().err  # re-derived, not trusted, not a traceback
    assert json.loads(path.read_text())  # and written again whole
    assert len(pd.read_parquet(out / "results.parquet")) == 1


def test_what_can_be_checked_before_work_is_checked_before(small_run, tmp_path, capsys, monkeypatch):
    """A missing browser before the report is rewritten; a missing backend before certification runs."""
    import shutil

    from mpcbench.solvers import registry

    run = tmp_path / "run"
    shutil.copytree(small_run / "run", run)
    before = _snapshot(run)
    _refused(capsys, "report", str(run), "--check", "--chromium", "/nonexistent", match="--check:")
    assert _snapshot(run) == before  # not rewritten
    monkeypatch.setattr(registry, "missing_modules", lambda name: ["acados_template"] if "acados" in name else [])
    grid = _grid(tmp_path, 'solvers = ["null", "acados-rti"]\n[[generator]]\nkind = "random-poses"\nname = "cp"\n'
                           "count = 50\ncertify = true\n")
    line = _refused(capsys, "run", grid, "--out", str(tmp_path / "o"),
                    match="solver = 'acados-rti': not installed")
    assert "certifying" not in line and not (tmp_path / "o").exists()  # one line: nothing was certified first


@pytest.mark.parametrize("call, match", [
    (lambda m: m.run("fig7", ["null"]), "scenarios = 'fig7': expected a Scenario"),
    (lambda m: m.run(m.builtin("fig7"), "null"), "solvers = 'null': expected a list of backend names"),
    (lambda m: m.run(m.builtin("fig7"), ["null"], timeout=-1), "timeout = -1"),
    (lambda m: m.run_episode(m.builtin("fig7")[0], "null", quality="bogus"), "quality = 'bogus': expected one of"),
    (lambda m: m.run_episode("fig7", "null"), "scenario = 'fig7': expected a Scenario"),
    (lambda m: m.load(42), "out = 42: expected a path"),
])
def test_the_python_api_names_a_wrong_argument(call, match):
    import mpcbench

    with pytest.raises((TypeError, ValueError), match=re.escape(match)):
        call(mpcbench)


def test_the_python_api_takes_a_path_as_text_and_limits_each_episode(small_run, tmp_path, monkeypatch):
    """load('str') works; run() without out isolates each episode with a time limit (a hang is a timeout row);
    an episode run in the process first does not change what a run's workers measure."""
    import mpcbench
    from mpcbench.solvers import registry
    from mpcbench.solvers.registry import BackendSpec

    assert len(mpcbench.load(str(small_run / "run")).results) == 2
    sc = mpcbench.builtin("fig7")[0].with_(max_steps=4)
    mpcbench.run_episode(sc, "rti-osqp")  # warms this process's caches, which forked workers inherit
    fresh = mpcbench.run(sc, ["rti-osqp"], out=tmp_path / "r", jobs=1).results.iloc[0]
    again = mpcbench.run(sc, ["rti-osqp"]).results.iloc[0]
    for col in ("quality_steps", "success_rate", "suboptimality_max", "u0_deviation", "succeeded"):
        assert fresh[col] == again[col] or (pd.isna(fresh[col]) and pd.isna(again[col])), col
    assert fresh.quality_steps >= 1
    registry.register("test-hang", BackendSpec("tests.helpers:HangingBackend"))
    try:
        hung = mpcbench.run(sc, ["test-hang"], timeout=2.0).results.iloc[0]
    finally:
        registry.unregister("test-hang")
    assert hung.status == "timeout" and "within 2 s" in hung.message


def test_numbers_are_numbers_in_lists_as_in_scalars(tmp_path, capsys):
    for field in ('goal = [" 7.8e-1 ", 0, 0]', 'dt = "0.2"', 'u_max = ["0.6", 0.785]'):
        grid = _grid(tmp_path, f'solvers = ["null"]\n[[scenario]]\nname = "s"\nbase = "fig7"\n{field}\n')
        _refused(capsys, "run", grid, "--out", str(tmp_path / "o"), match=field.split(" =")[0] + " = ")


def test_history_finds_what_run_recorded_beside_its_out(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("MPCBENCH_HISTORY", raising=False)
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "mine" / "fig7"
    assert main(["run", "--scenarios", "fig7", "--solvers", "null", "--out", str(out), "--quiet",
                 "--quality", "off"]) == 0
    assert "history" in capsys.readouterr().out  # the last line names where it went
    assert main(["history", "--out", str(out)]) == 0
    assert "fig7" in capsys.readouterr().out
    line = _refused(capsys, "history", match="no such database")  # ./runs/history.sqlite: none here
    assert "pass --out DIR" in line


def test_agree_isolates_each_backend_and_bounds_its_states(tmp_path, capsys):
    """A backend that raises or hangs is a row of agree's table; --states 10^9 is refused in one line."""
    from mpcbench.solvers import registry
    from mpcbench.solvers.registry import BackendSpec

    _refused(capsys, "agree", "--scenarios", "fig7", "--solvers", "null", "--states", "1000000000",
             "--out", str(tmp_path / "big"), match="states = 1000000000: expected 1 to 1000")
    out = tmp_path / "agree"
    registry.register("test-crash", BackendSpec("tests.helpers:FailingSetupBackend"))
    registry.register("test-hang", BackendSpec("tests.helpers:HangingBackend"))
    try:  # HangingBackend never returns from its second solve: its warm answer
        assert main(["agree", "--scenarios", "fig7", "--solvers", "rti-osqp,test-crash,test-hang", "--states", "2",
                     "--timeout", "3", "--out", str(out)]) == 0
    finally:
        registry.unregister("test-crash")
        registry.unregister("test-hang")
    t = pd.read_parquet(out / "agreement.parquet").set_index(["solver", "state", "start"])
    assert len(t) == 3 * (1 + 2)
    assert t.loc[("test-hang", 1, "warm"), "status"] == "timeout"
    assert "within 3 s" in t.loc[("test-hang", 1, "warm"), "message"]
    assert t.loc[("test-hang", 0, "cold"), "status"] != "timeout"  # its first solve returns
    assert (t.loc["test-crash"].status == "crashed").all()
    assert all("RuntimeError: deliberate failure in setup" in m for m in t.loc["test-crash"].message)
    assert (t.loc["rti-osqp"].status != "crashed").all() and (out / "agreement.html").is_file()


def test_an_axis_is_a_column_never_a_label_that_lies(tmp_path, capsys):
    """A profile varied in the grid and on the command line is refused; runs that differ only in
    --profile pair across it in compare, which lists the change."""
    grid = _grid(tmp_path, 'solvers = ["null"]\n[[scenario]]\nname = "s"\nbase = "fig7"\nmax_steps = 2\n'
                           '[scenario.grid]\nprofile = ["default", "low-accuracy"]\n')
    _refused(capsys, "run", grid, "--profile", "high-accuracy", "--out", str(tmp_path / "o"),
             match="is varied along profile already")
    runs = []
    for profile in ("default", "high-accuracy"):
        out = tmp_path / profile
        assert main(["run", "--scenarios", "fig7", "--solvers", "rti-osqp", "--profile", profile,
                     "--out", str(out), "--quiet", "--no-history", "--quality", "off"]) == 0
        runs.append(out)
    from mpcbench.bench.judge import compare as cmp
    from mpcbench.bench.record.store import load_run

    c = cmp.compare(load_run(runs[0]), load_run(runs[1]))
    assert len(c.pairs) == 1 and c.pairs.matched_by.iloc[0] == "label, across profile or warm start"
    changes = c.config_changes.set_index("field")
    assert changes.loc["profile", "base"] == "default" and changes.loc["profile", "new"] == "high-accuracy"
    assert "1 paired across a profile or warm start" in cmp.verdict_lines(c)[0]


def test_a_models_names_never_replace_the_harness_columns(monkeypatch):
    """A (plugin) model whose state is named like a harness step column is refused when a scenario uses it."""
    from dataclasses import replace

    from mpcbench.bench.define.scenarios import builtin
    from mpcbench.solvers import models
    from mpcbench.solvers.problem import ProblemError

    unicycle = models.MODELS["unicycle"]
    monkeypatch.setitem(models.MODELS, "clash", replace(unicycle, name="clash", states=("x", "y", "error")))
    sc = builtin("fig7")[0]
    with pytest.raises(ProblemError, match="its state or control 'error' would replace the harness's step column"):
        sc.with_(model="clash")
    with pytest.raises(ProblemError, match="start"):
        sc.with_(start=("0.5", 0.0, 0.0))  # numbers only, as everywhere
