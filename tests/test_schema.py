"""One result schema, one status vocabulary, one record per backend; no import cycles."""

import ast
import json
import sqlite3
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mpcbench.bench import studies
from mpcbench.bench.define.grid import GridError, load
from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.episode import run_episode
from mpcbench.bench.record import history, schema, store
from mpcbench.bench.record.status import FAILURES, Status
from mpcbench.solvers import registry
from mpcbench.solvers.base import StepStatus

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("solvers", "bench", "reports")


def test_status_vocabulary_orders_and_classifies():
    assert [s.value for s in Status] == ["converged", "max_steps", "stuck", "collision", "overrun",
                                         "solver_failed", "timeout", "crashed"]
    assert [s.severity for s in Status] == list(range(8))
    assert {s for s in Status if s.failed} == FAILURES == {Status.OVERRUN, Status.SOLVER_FAILED, Status.TIMEOUT,
                                                           Status.CRASHED}
    assert Status.rank("no such status") > Status.CRASHED.severity
    assert StepStatus.ACCEPTABLE.success and not StepStatus.MAX_ITER.success


def test_every_column_an_episode_writes_is_declared():
    sc = builtin("fig8-9")[0].with_(max_steps=4)
    ep = run_episode(sc, "sqp-osqp")
    model = sc.problem.dynamics
    family_e = {f"final_{s}" for s in model.states}
    family_s = set(model.states) | set(model.controls) | {f"pred_{s}" for s in model.states}
    summary_keys = set(ep.summary) - family_e
    assert summary_keys <= set(schema.dtypes(schema.EPISODE)), summary_keys - set(schema.dtypes(schema.EPISODE))
    step_keys = {k for row in ep.steps for k in row} - family_s
    assert step_keys <= set(schema.dtypes(schema.STEP)), step_keys - set(schema.dtypes(schema.STEP))
    steps = store.steps_frame(ep.steps)
    assert steps.steady.tolist() == [False, True, True, True]  # the first solve is reported apart
    assert steps.solver_ok.all() and set(steps.solver_status) == {"solved"}


def test_results_frame_declares_dtypes_and_derives_failed():
    rows = [{"episode_id": "a", "scenario": "s", "variant": "", "solver": "x", "status": "crashed"},
            {"episode_id": "b", "scenario": "s", "variant": "", "solver": "y", "status": "converged"}]
    df = store.results_frame(rows)
    for col, dtype in schema.dtypes(schema.EPISODE).items():
        assert str(df[col].dtype).lower().startswith(dtype[:3]), col
    assert df.failed.tolist() == [True, False]
    assert df.steps.tolist() == [-1, -1]


def test_a_run_made_by_the_previous_schema_reads_in_todays():
    run = store.load_run(ROOT / "baselines" / "ci")
    raw = pd.read_parquet(ROOT / "baselines" / "ci" / "steps.parquet")
    assert "time_solve_s" in raw and "steady" not in raw  # the committed baseline predates the schema
    assert {"steady", "inner_time_s", "prepare_time_s", "solver_ok"} <= set(run.steps.columns)
    assert (run.steps.steady == (run.steps.step > 0)).all()
    assert "failed" in run.results and not run.results.failed.any()


OLD_SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    run_id TEXT PRIMARY KEY, date TEXT, git_commit TEXT, git_dirty INTEGER, machine TEXT,
    packages TEXT, command TEXT, mpcbench_version TEXT);
CREATE TABLE IF NOT EXISTS summaries (
    run_id TEXT REFERENCES runs(run_id), scenario TEXT, variant TEXT, solver TEXT,
    status TEXT, converged INTEGER, steps INTEGER, final_error REAL, min_clearance REAL,
    PRIMARY KEY (run_id, scenario, variant, solver));
"""  # a database made before the schema drove the history (fewer columns)


def test_history_made_by_an_older_version_is_migrated(tmp_path):
    db = tmp_path / "old.sqlite"
    conn = sqlite3.connect(db)
    conn.executescript(OLD_SCHEMA)
    conn.execute("INSERT INTO runs (run_id, date) VALUES ('old', '2026-01-01')")
    conn.execute("INSERT INTO summaries VALUES ('old', 'fig7', '', 'ipopt-ms', 'converged', 1, 32, 0.0099, 1e9)")
    conn.commit()
    conn.close()
    results = store.results_frame([{"episode_id": "e", "scenario": "fig7", "variant": "", "solver": "ipopt-ms",
                                     "status": "converged", "converged": True, "steps": 31, "final_error": 0.0098,
                                     "solve_time_median_s": 0.002, "deadline_misses": 0}])
    history.record(db, results, {"date": "2026-02-01"})
    df = history.trend(db)
    assert df.run_id.iloc[0] == "old" and len(df) == 2
    for c in schema.history_columns():
        assert c.name in df, c.name
    assert df.steps.tolist() == [32, 31]
    assert pd.isna(df.solve_time_median_s.iloc[0]) and df.solve_time_median_s.iloc[1] == 0.002
    conn = sqlite3.connect(db)
    assert history.migrate(conn) == []  # already in today's schema
    conn.close()


@pytest.mark.parametrize(("rule", "base", "new", "verdict"), [
    (schema.by_name(schema.EPISODE)["steps"].rule, 30, 33, 0),  # tolerance max(2, 3) = 3: not beyond
    (schema.by_name(schema.EPISODE)["steps"].rule, 30, 34, 1),
    (schema.by_name(schema.EPISODE)["steps"].rule, 30, 26, -1),
    (schema.by_name(schema.EPISODE)["final_error"].rule, 0.01, 0.021, 1),
    (schema.by_name(schema.EPISODE)["final_error"].rule, 0.01, 0.02, 0),
    (schema.by_name(schema.EPISODE)["min_clearance"].rule, 0.0, -0.002, 1),
    (schema.by_name(schema.EPISODE)["min_clearance"].rule, np.inf, -0.5, 0),
    (schema.by_name(schema.EPISODE)["status"].rule, "converged", "stuck", 1),
    (schema.by_name(schema.EPISODE)["converged"].rule, False, True, -1),
    (schema.by_name(schema.EPISODE)["control_variation"].rule, 3.3, 4.2, 1),  # > 3.3 * 1.25 + 0.05
    (schema.by_name(schema.EPISODE)["control_variation"].rule, 3.3, 4.1, 0),
])
def test_regression_rules(rule, base, new, verdict):
    assert rule.judge(base, new, integer=isinstance(base, int) and not isinstance(base, bool))[0] == verdict


def test_every_record_builds_the_backend_it_describes():
    for name in registry.available():
        spec = registry.REGISTRY[name]
        backend = registry.create(name)
        described = json.loads(json.dumps(spec.describe()))
        assert described["settings"] == spec.settings_for()
        if spec.qp is not None:
            route = backend.route  # type: ignore[attr-defined]
            assert route.form == spec.qp_form, name
            assert route.settings == spec.settings_for(), name  # passed on verbatim
        else:
            assert backend.settings == spec.settings_for(), name  # type: ignore[attr-defined]
        assert spec.reference is None or spec.reference in registry.REGISTRY, name
    assert {p.name for s in registry.REGISTRY.values() for p in s.requires} <= set(registry.packages())


def test_studies_are_declared_by_scenarios(tmp_path):
    assert all("prediction_error" in s.studies for s in builtin("euler-vs-rk4"))
    assert not builtin("fig7")[0].studies
    grid = tmp_path / "g.toml"
    grid.write_text('[[scenario]]\nname = "a"\nbase = "fig7"\nstudies = ["nope"]\n')
    with pytest.raises(GridError, match="studies = 'nope': unknown study"):
        load(grid)
    assert set(studies.STUDIES) == {"prediction_error", "scaling"}


def _imports(path: Path, module: str) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        for n in names:
            assert n.split(".")[0] not in PACKAGES, f"{path}: imports {n}; the import name is mpcbench.{n}"
            if n.startswith("mpcbench."):
                out.add(n.removeprefix("mpcbench."))
    return out


def _graph() -> dict[str, set[str]]:
    files = {".".join(p.relative_to(ROOT).with_suffix("").parts): p
             for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    files = {k.removesuffix(".__init__"): v for k, v in files.items()}
    graph = {}
    for mod, path in files.items():
        deps = set()
        for name in _imports(path, mod):
            while name not in files and "." in name:
                name = name.rsplit(".", 1)[0]
            if name in files and name != mod and not mod.startswith(name + "."):
                deps.add(name)
        graph[mod] = deps
    return graph


def test_no_import_cycles_and_layers_point_down():
    graph = _graph()
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for dep in graph[node]:
            if state.get(dep) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*path[path.index(dep):], dep]))
            if dep not in state:
                visit(dep, [*path, dep])
        state[node] = 2

    for mod in graph:
        if mod not in state:
            visit(mod, [mod])
    for mod, deps in graph.items():
        layer = mod.split(".")[0]
        if layer == "solvers":
            assert all(d.startswith("solvers") for d in deps), (mod, deps)
        if layer == "reports":
            assert all(d.startswith("reports") for d in deps), (mod, deps)


# mpcbench.bench's subpackages, the path of a run from the bottom up: each imports only those before it
FLOORS = ("record", "define", "judge", "execute", "studies")


def test_the_bench_subpackages_import_only_the_floors_below_them():
    graph = _graph()
    floors = sorted({mod.split(".")[1] for mod in graph if mod.startswith("bench.") and mod.count(".") >= 1})
    assert set(FLOORS) <= set(floors) and set(floors) - set(FLOORS) <= {"api", "cli"}, floors
    for mod, deps in graph.items():
        if not mod.startswith("bench.") or mod.split(".")[1] in ("api", "cli"):
            continue
        floor = FLOORS.index(mod.split(".")[1])
        for dep in deps:
            if dep.startswith("bench."):
                assert dep.split(".")[1] in FLOORS[:floor + 1], f"{mod} imports {dep}, a floor above it"


def test_no_episode_status_literal_is_compared_outside_the_vocabulary():
    """Status strings are compared only through ``bench/record/status.py`` (``Status``), never as literals."""
    import ast
    from pathlib import Path

    from mpcbench.bench.record.status import Status

    names = {str(s) for s in Status}
    root = Path(__file__).resolve().parents[1]
    found = []
    for folder in ("solvers", "bench", "reports"):
        for path in (root / folder).rglob("*.py"):
            if path.name == "status.py" and folder == "bench":
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Compare):
                    operands = [node.left, *node.comparators]
                    literals = [o for o in operands if isinstance(o, ast.Constant) and o.value in names]
                    literals += [e for o in operands if isinstance(o, (ast.List, ast.Tuple, ast.Set))
                                 for e in o.elts if isinstance(e, ast.Constant) and e.value in names]
                    if literals:
                        found.append(f"{path.relative_to(root)}:{node.lineno}")
                elif isinstance(node, ast.Call) and getattr(node.func, "attr", "") in ("eq", "ne", "isin"):
                    args = [a for a in node.args if isinstance(a, ast.Constant) and a.value in names]
                    args += [e for a in node.args if isinstance(a, (ast.List, ast.Tuple, ast.Set))
                             for e in a.elts if isinstance(e, ast.Constant) and e.value in names]
                    if args:
                        found.append(f"{path.relative_to(root)}:{node.lineno}")
    assert not found, found


def test_no_function_is_longer_than_60_lines():
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    long = []
    for folder in ("bench", "solvers", "reports", "tools", "tests", "examples"):
        for path in sorted((root / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    length = (node.end_lineno or node.lineno) - node.lineno + 1
                    if length > 60:
                        long.append(f"{path.relative_to(root)}:{node.lineno} {node.name} ({length} lines)")
    assert not long, long
