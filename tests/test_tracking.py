"""Tracking: a reference that moves along the horizon, in every kind of backend, and its measures."""

import math

import numpy as np
import pandas as pd
import pytest

from mpcbench.bench.define import tracks
from mpcbench.bench.define.scenarios import builtin
from mpcbench.bench.execute.episode import run_episode
from mpcbench.solvers import registry
from mpcbench.solvers.base import StepResult, StepStatus
from mpcbench.solvers.problem import ProblemError, horizon_reference
from mpcbench.solvers.qp import forms

LINE = {"kind": "line", "start": [-1.0, -0.5], "heading": 0.4, "speed": 0.5, "duration": 3.0}


def lemniscate():
    return builtin("lemniscate")[0]


def short_line(**changes):
    return lemniscate().with_(**{"track": LINE, "start": None, "max_steps": 60} | changes)


# -- the reference -----------------------------------------------------------------------------
def test_a_goal_or_a_reference_along_the_horizon():
    goal = np.array([1.0, 2.0, 0.5])
    ref = horizon_reference(goal, 4, 3)
    assert ref.shape == (5, 3) and np.all(ref == goal)
    rows = np.arange(15.0).reshape(5, 3)
    assert horizon_reference(rows, 4, 3) is not None and np.array_equal(horizon_reference(rows, 4, 3), rows)
    with pytest.raises(ValueError, match=r"goal of shape \(4, 3\): expected \(3,\) or a reference of shape "
                                         r"\(5, 3\)"):
        horizon_reference(rows[:4], 4, 3)


def test_the_tracks_poses_start_end_and_heading():
    lem = tracks.parse({"kind": "lemniscate", "size": 1.0, "period": 20.0})
    start, quarter, end = lem.poses(np.array([0.0, 5.0, 20.0]))
    assert np.allclose(start, [0.0, 0.0, math.pi / 4]) and np.allclose(end, start)  # a closed figure eight
    assert np.allclose(quarter[:2], [1.0, 0.0]) and np.isclose(quarter[2], -math.pi / 2)  # the right lobe's tip
    line = tracks.parse(LINE)
    c, s = math.cos(0.4), math.sin(0.4)
    want = [[-1 + c, -0.5 + s, 0.4], [-1 + 1.5 * c, -0.5 + 1.5 * s, 0.4]]  # held after its 3 s
    assert np.allclose(line.poses(np.array([2.0, 9.0])), want)
    lane = tracks.parse({"kind": "lane-change", "offset": 0.5, "at": 2.0, "over": 4.0, "speed": 0.5})
    y = lane.poses(np.array([0.0, 2.0, 4.0, 6.0, 12.0]))[:, 1]
    assert np.allclose(y, [0.0, 0.0, 0.25, 0.5, 0.5])  # the quintic's midpoint at half the change
    # the heading is unwrapped: two laps turn back to where they began, not by 2 pi jumps
    two = tracks.parse({"kind": "lemniscate", "laps": 2}).poses(np.arange(0, 40.01, 0.1))
    assert np.max(np.abs(np.diff(two[:, 2]))) < 0.2


def test_a_scenario_on_a_track_starts_on_it_and_ends_at_its_last_pose():
    sc = short_line()
    first, last = tracks.parse(LINE).poses(np.array([0.0, 3.0]))
    assert np.allclose(sc.start, first) and np.allclose(sc.problem.goal, last)
    ref = sc.reference_states(10)
    assert ref.shape == (10 + sc.problem.horizon + 1, 3)
    assert np.allclose(ref[4], tracks.parse(LINE).poses(np.array([0.4]))[0])
    assert np.allclose(ref[-1], last)  # held once the track has ended
    assert sc.config()["track"] == {"kind": "line", "start": [-1.0, -0.5], "heading": 0.4, "speed": 0.5,
                                    "duration": 3.0}
    assert "track" not in builtin("fig7")[0].config()  # point stabilization keeps its ids
    assert any("Follows a line track" in note for note in sc.lived_notes())


class Recorder:
    """Answers zero controls and keeps what each step was solved towards."""

    name = "recorder"

    def setup(self, problem):
        self.N, self.nu, self.seen = problem.horizon, problem.dynamics.nu, []

    def solve(self, state, goal):
        self.seen.append(np.array(goal))
        us = np.zeros((self.N, self.nu))
        return StepResult(u=us[0], u_plan=us, x_plan=np.tile(state, (self.N + 1, 1)), status=StepStatus.SOLVED,
                          native_status="recorded", iterations=1, cost=0.0)


def test_each_step_is_solved_towards_the_track_along_its_horizon():
    sc = short_line(max_steps=40)
    rec = Recorder()
    ep = run_episode(sc, "recorder", rec, quality="off")
    ref = sc.reference_states(sc.max_steps)
    n = sc.problem.horizon
    assert len(rec.seen) == 40 and all(g.shape == (n + 1, 3) for g in rec.seen)
    for k in (0, 7, 39):
        assert np.array_equal(rec.seen[k], ref[k: k + n + 1])
    # standing still: the loop cannot converge before the track ends, and the distance grows with it
    assert ep.summary["status"] == "max_steps"
    assert math.isclose(ep.summary["tracking_max"], 1.5, rel_tol=1e-9)  # 3 s at 0.5 m/s
    dist = 0.5 * np.minimum(np.arange(31) * 0.1, 3.0)
    assert math.isclose(ep.summary["tracking_rms"], float(np.sqrt(np.mean(dist**2))), rel_tol=1e-9)


# -- every kind of backend follows the same figure eight ------------------------------------------
KINDS = ["ipopt-ms", "fatrop-ms", "sqp-osqp", "rti-osqp", "rti-hpipm", "rti-qpsolvers-daqp", "cvxpy-osqp",
         "acados-rti"]


@pytest.fixture(scope="module")
def followed():
    sc = lemniscate()
    return {name: run_episode(sc, name, quality="off").summary for name in KINDS
            if registry.is_available(name)}


@pytest.mark.parametrize("name", KINDS)
def test_every_kind_of_backend_follows_the_lemniscate(followed, name):
    if name not in followed:
        pytest.skip(f"{name} is not available here")
    s, ref = followed[name], followed["ipopt-ms"]
    assert s["status"] == "converged" and s["steps"] == 201  # the loop ends with the track (20 s at dt 0.1)
    assert s["tracking_rms"] < 0.005 and s["tracking_max"] < 0.015
    # exact and one-QP-a-step backends follow the same path to a fraction of a millimetre
    assert abs(s["tracking_rms"] - ref["tracking_rms"]) < 1e-4
    assert abs(s["closed_loop_cost"] - ref["closed_loop_cost"]) < 1e-2 * ref["closed_loop_cost"]


def test_the_sparse_qp_objective_is_the_cost_against_a_moving_reference():
    sc = lemniscate()
    layout = forms.Layout.from_problem(sc.problem)
    rng = np.random.default_rng(3)
    ref = sc.reference_states(0)[: layout.N + 1] + 0.1 * rng.standard_normal((layout.N + 1, 3))
    xs, us = rng.standard_normal((layout.N + 1, 3)), rng.standard_normal((layout.N, 2))
    z = layout.stack(xs, us)
    qp = 0.5 * z @ (layout.hessian @ z) + forms.linear_cost(layout, ref) @ z
    assert math.isclose(qp + layout.cost_offset(ref), layout.cost(xs, us, ref), rel_tol=1e-12)
    # and the NLP's objective is the same cost
    nlp = registry.create("ipopt-ms")
    nlp.setup(sc.problem)
    res = nlp.solve(np.array(sc.start), ref)
    assert math.isclose(res.cost, layout.cost(res.x_plan, res.u_plan, ref), rel_tol=1e-9)


def test_a_csv_track_is_the_same_reference_as_the_analytic_one(tmp_path):
    lem = tracks.parse({"kind": "lemniscate"})
    t = np.arange(0.0, 20.0001, 0.05)
    poses = lem.poses(t)
    path = tmp_path / "poses.csv"
    rows = "".join(f"{a:.6f},{b:.9f},{c:.9f}\n" for a, (b, c, _) in zip(t, poses, strict=True))
    path.write_text("t,x,y\n" + rows)
    made = tracks.parse({"csv": "poses.csv"}, tmp_path)  # theta: the direction of travel
    assert made.kind == "csv" and made.duration == 20.0 and len(made.digest) == 64
    times = np.arange(0.0, 20.0, 0.1)
    got, want = made.poses(times), lem.poses(times)
    assert np.max(np.abs(got[:, :2] - want[:, :2])) < 1e-3
    assert np.max(np.abs(got[:, 2] - want[:, 2])) < 0.02
    sc = lemniscate().with_(track=made)
    assert sc.config()["track"] == {"kind": "csv", "sha256": made.digest, "rows": len(t)}


@pytest.mark.parametrize("table, message", [
    ({"kind": "circle"}, "track.kind = 'circle': expected one of lemniscate, line, lane-change, csv"),
    ({"kind": "line", "radius": 1}, "track.radius = 1: not a key of a line track"),
    ({"kind": "lemniscate", "size": -1}, "track.size = -1.0: expected a positive number"),
    ({"kind": "lemniscate", "laps": 0.5}, "track.laps = 0.5: expected a whole number of laps"),
    ({"kind": "line", "start": [0, "a"]}, r"track.start = \[0, 'a'\]: expected \[x, y\]"),
    ({"csv": "nowhere.csv"}, "track.csv = 'nowhere.csv': cannot read"),
    ("lemniscate", "track = 'lemniscate': expected a table"),
])
def test_a_bad_track_is_refused_in_one_line(table, message):
    with pytest.raises(ProblemError, match=message):
        lemniscate().with_(track=table)


def test_a_csv_that_is_a_device_or_too_large_is_refused_without_reading_it(tmp_path):
    with pytest.raises(ProblemError, match=r"track.csv = '/dev/zero': not a regular file"):
        tracks.parse({"csv": "/dev/zero"})
    big = tmp_path / "big.csv"
    with big.open("wb") as f:
        f.truncate(tracks.MAX_BYTES + 10)  # sparse: nothing is written
    with pytest.raises(ProblemError, match="larger than 16 MiB"):
        tracks.parse({"csv": str(big)})


def test_a_csv_whose_times_go_back_is_refused(tmp_path):
    (tmp_path / "back.csv").write_text("t,x,y\n0,0,0\n1,1,0\n0.5,2,0\n")
    with pytest.raises(ProblemError, match=r"track.csv = .*back.csv.*expected strictly increasing times from 0"):
        tracks.parse({"csv": str(tmp_path / "back.csv")})


def test_a_loop_too_short_for_its_track_is_refused():
    with pytest.raises(ProblemError, match=r"max_steps = 100: the track lasts 20 s, 200 steps of dt 0.1"):
        lemniscate().with_(max_steps=100)


def test_a_backend_that_lacks_tracking_is_refused_by_name():
    from dataclasses import replace

    spec = replace(registry.REGISTRY["ipopt-ms"], lacks={"track": "its solve takes a fixed goal only"})
    assert spec.rejects(lemniscate().problem, track=True) == "a track: its solve takes a fixed goal only"
    assert spec.rejects(lemniscate().problem, track=False) is None


def test_a_grid_of_tracks_runs_and_reports_how_each_backend_followed(tmp_path):
    from mpcbench.bench.cli import main

    t = np.arange(0.0, 3.0001, 0.25)
    (tmp_path / "wave.csv").write_text("t,x,y\n" + "".join(f"{a},{-1 + 0.4 * a},{0.2 * math.sin(a)}\n" for a in t))
    grid = tmp_path / "tracks.toml"
    grid.write_text('solvers = ["ipopt-ms", "rti-osqp"]\n'
                    '[[scenario]]\nname = "wave"\nbase = "lemniscate"\ntrack = { csv = "wave.csv" }\n'
                    'max_steps = 60\n'
                    '[[scenario]]\nname = "straight"\nbase = "lemniscate"\nmax_steps = 60\n'
                    'track = { kind = "line", start = [-1.0, -0.5], heading = 0.4, speed = 0.5, duration = 3 }\n')
    out = tmp_path / "out"
    assert main(["run", str(grid), "--quality", "off", "--out", str(out), "--no-history", "--quiet"]) == 0
    results = pd.read_parquet(out / "results.parquet")
    assert sorted(results.track) == ["csv", "csv", "line", "line"]
    assert (results.status == "converged").all() and (results.tracking_rms < 0.02).all()
    text = (out / "report.md").read_text()
    assert "## Tracking" in text and "How each backend followed each track" in text
    assert "green dashes: the track" in text
    bad = tmp_path / "bad.toml"
    bad.write_text('[[scenario]]\nname = "x"\nbase = "lemniscate"\ntrack = { kind = "spiral" }\n')
    assert main(["run", str(bad), "--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad").exists()
