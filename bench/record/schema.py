"""The result schema, declared once: every column of results.parquet and steps.parquet.

Each ``Column`` says its name, dtype, level (``episode``: one row per episode in
results.parquet; ``step``: one row per closed-loop step in steps.parquet), unit, the rule by
which ``mpcbench compare`` calls a change a regression (in the style of pytest-benchmark's
RegressionCheck), whether the history database keeps it, and its label in the report. The
store's frames and dtypes, the history table and its migration, compare's quality checks and
the report's episode table are all derived from ``COLUMNS``.

Adding a metric: return it from a function in ``bench/judge/metrics.py`` and declare it here.
Columns that depend on the model (``final_<state>``, ``<state>``, ``<control>``,
``pred_<state>``) are not declared one by one: they are float64 (lists for ``pred_``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.bench.record.status import FAILURES, Status
from mpcbench.solvers.base import SUCCESS

EPISODE, STEP = "episode", "step"
SQL_TYPES = {"string": "TEXT", "int64": "INTEGER", "bool": "INTEGER", "float64": "REAL"}
DEFAULTS: dict[str, Any] = {"string": "", "int64": -1, "bool": False, "float64": math.nan}


# -- regression rules -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Threshold:
    """A numeric change beyond a tolerance: ``direction`` +1 when larger is worse, -1 when smaller is.

    The tolerance is ``max(abs, rel * |base|)`` (``combine="max"``) or ``abs + rel * |base|``
    (``"sum"``); ``rel`` rounds to whole units for integer columns. ``converged_only``: judged
    only when both episodes converged. Non-finite values are never judged.
    """

    direction: int
    abs: float = 0.0
    rel: float = 0.0
    combine: str = "max"
    converged_only: bool = False
    worse: str = "worse"
    better: str | None = None

    def tolerance(self, base: float, integer: bool) -> float:
        """How far ``new`` may move from ``base`` in the bad direction."""
        rel = round(self.rel * abs(base)) if integer else self.rel * abs(base)
        return max(self.abs, rel) if self.combine == "max" else self.abs + rel

    def judge(self, base: Any, new: Any, integer: bool = False) -> tuple[int, float]:
        """(+1 worse, -1 better, 0 neither) and the tolerance used."""
        b, n = float(base), float(new)
        if not (math.isfinite(b) and math.isfinite(n)):
            return 0, math.nan
        tol = self.tolerance(b, integer)
        move = self.direction * (n - b)
        return (1 if move > tol else -1 if move < -tol and self.better else 0), tol


@dataclass(frozen=True)
class Flip:
    """A flag whose change to ``bad`` is a regression (and away from it an improvement)."""

    bad: bool
    worse: str = "worse"
    better: str | None = None

    def judge(self, base: Any, new: Any, integer: bool = False) -> tuple[int, float]:
        """(+1 worse, -1 better, 0 neither) and no tolerance."""
        b, n = bool(base), bool(new)
        if b == n:
            return 0, math.nan
        return (1 if n == self.bad else -1 if self.better else 0), math.nan


@dataclass(frozen=True)
class Ranked:
    """A category whose rank (``rank(value)``, higher is worse) may not grow."""

    rank: Callable[[str], int]
    worse: str = "worse"
    better: str | None = None

    def judge(self, base: Any, new: Any, integer: bool = False) -> tuple[int, float]:
        """(+1 worse, -1 better, 0 neither) and no tolerance."""
        rb, rn = self.rank(str(base)), self.rank(str(new))
        return (1 if rn > rb else -1 if rn < rb and self.better else 0), math.nan


Rule = Threshold | Flip | Ranked


@dataclass(frozen=True)
class Column:
    """One column of the results.

    Attributes
    ----------
    name : column name
    dtype : ``string``, ``int64``, ``bool``, ``float64`` or ``list`` (steps only)
    level : ``episode`` or ``step``
    unit : physical unit, ``""`` if none
    description : one line
    rule : how compare judges a change (``None``: it does not)
    history : whether the history database keeps it
    report : its label in the report's episode table (``None``: not shown)
    fmt : how compare prints its values
    shown_by : the column whose values compare prints for a change of this one (``""``: its own)

    """

    name: str
    dtype: str
    level: str
    unit: str = ""
    description: str = ""
    rule: Rule | None = None
    history: bool = False
    report: str | None = None
    fmt: str = ""
    shown_by: str = ""


def _e(name: str, dtype: str, unit: str = "", description: str = "", **kw: Any) -> Column:
    return Column(name, dtype, EPISODE, unit, description, **kw)


def _s(name: str, dtype: str, unit: str = "", description: str = "", **kw: Any) -> Column:
    return Column(name, dtype, STEP, unit, description, **kw)


COLUMNS: tuple[Column, ...] = (
    # identity
    _e("episode_id", "string", description="hash of configuration, backend and mpcbench version"),
    _e("config_key", "string", description="the same hash without the version (compare pairs by it)"),
    _e("scenario", "string", report="scenario", history=True),
    _e("variant", "string", report="variant", history=True),
    _e("solver", "string", report="backend", history=True),
    _e("figure", "string"),
    _e("horizon", "int64", report="N"),
    _e("nx", "int64", description="the number of states"),
    _e("integrator", "string", report="integrator"),
    _e("dt", "float64", "s"),
    _e("plant", "string"),
    _e("seed", "int64"),
    _e("profile", "string", description="tolerance profile", report="profile", history=True),
    _e("warm_start", "string", description="warm-start policy", report="warm start", history=True),
    _e("knob", "string", description="the generator parameter a difficulty sweep varies (empty outside one)"),
    _e("knob_value", "float64", description="its value in this scenario"),
    _e("budget_ms", "float64", "ms", "the compute budget of a step (NaN: none)", report="budget", history=True),
    _e("cpu_factor", "float64", "", "measured step times x this before the budget is applied (a slower computer)"),
    _e("on_overrun", "string", description="what a step that missed its budget applied (empty: no budget)"),
    _e("track", "string", description="the kind of track the episode follows (empty: a fixed goal)"),
    # outcome
    _e("status", "string", description="the episode-status vocabulary (bench/record/status.py)",
       rule=Ranked(Status.rank, "status worse", "status better"), history=True, report="status"),
    _e("failed", "bool", description="the backend, not the task, ended the episode"),
    _e("termination", "string", description="why the loop ended (differs from status on a collision)",
       report="termination"),
    _e("converged", "bool", rule=Flip(False, "no longer converges", "now converges"), history=True,
       shown_by="status"),
    _e("collided", "bool", rule=Flip(True, "new collision"), shown_by="min_clearance"),
    _e("collision_depth", "float64", "m", "how far the robot cut into the grown obstacle (0: no collision)"),
    _e("collision_at", "string", description="`node` (a sampled state is inside) or `between samples`"),
    _e("steps", "int64", description="closed-loop MPC steps",
       rule=Threshold(+1, abs=2, rel=0.1, converged_only=True, worse="more steps (> +{tol:g})",
                      better="fewer steps"),
       history=True, report="steps", fmt="d"),
    _e("final_error", "float64", "m", "||x - goal||_2 at the end",
       rule=Threshold(+1, abs=0.01, rel=0.1, combine="sum", worse="larger final error"),
       history=True, report="final error", fmt=".4f"),
    _e("min_clearance", "float64", "m", "smallest robot-obstacle boundary distance (negative: collision)",
       rule=Threshold(-1, abs=1e-3, worse="smaller clearance"), history=True, report="min clearance",
       fmt=".4f"),
    _e("path_length", "float64", "m", report="path length"),
    _e("control_effort", "float64", "", "sum_k ||u_k||^2 dt"),
    _e("control_variation", "float64", "", "sum_k ||u_k - u_(k-1)||_2: how much the applied controls jump",
       rule=Threshold(+1, abs=0.05, rel=0.25, combine="sum", worse="jumpier controls"), history=True,
       report="control variation", fmt=".3f"),
    _e("closed_loop_cost", "float64", "", "the stage cost summed along the applied trajectory"),
    _e("tracking_rms", "float64", "m", "RMS distance of the robot's position from the track's, over the track "
       "(NaN: no track)", rule=Threshold(+1, abs=0.005, rel=0.1, combine="sum", worse="larger tracking error"),
       history=True, fmt=".4f"),
    _e("tracking_max", "float64", "m", "the largest distance of the robot's position from the track's", fmt=".4f"),
    # beside the scenario's reference outcome (certified or referenced generators, bench/execute/certify.py)
    _e("vs_reference", "string", description="same, worse or better than the reference (empty: no reference)",
       rule=Ranked(lambda v: {"better": 0, "worse": 2}.get(v, 1), "worse than the reference",
                   "now as good as the reference"), history=True, report="vs reference"),
    _e("reference_status", "string", description="how the reference's episode ended"),
    _e("steps_vs_reference", "float64", "", "steps minus the reference's (both converged)",
       report="steps vs reference", fmt="+.0f"),
    _e("cost_vs_reference", "float64", "", "closed-loop cost over the reference's (both converged)",
       report="cost vs reference", fmt=".3f"),
    _e("reference_solved", "bool", description="the reference's closed loop converged on this scenario"),
    _e("failure_kind", "string", description="formulation (neither it nor the reference reached the goal "
                                             "cleanly) or solver, for an episode that did not succeed"),
    _e("succeeded", "bool", description="converged, and a closed loop as good as the reference's (cost, control "
                                        "variation, accurate steps: bench/judge/attribution.py RULES)",
       rule=Flip(False, "no longer succeeds", "now succeeds"), history=True, report="succeeded"),
    _e("lacks", "string", description="what an episode that did not succeed lacks (empty when it succeeded)",
       report="lacks"),
    # the plans' quality on the exact NLP (bench/judge/quality.py), measured off the clock
    *(c for name, unit, what in (("dyn_gap", "", "largest dynamics gap under the problem's integrator"),
                                 ("u_violation", "", "largest control-bound violation of a plan"),
                                 ("x_violation", "", "largest state-bound violation of a plan"),
                                 ("obs_violation", "m", "largest obstacle violation at the nodes"),
                                 ("suboptimality", "", "relative objective gap to the reference solve"))
      for c in (_e(f"{name}_max", "float64", unit, f"{what}, over the episode", history=name == "suboptimality"),
                _e(f"{name}_p95", "float64", unit, f"{what}, 95th percentile over the steps"))),
    _e("u0_deviation", "float64", "", "largest |u0 - u0_ref| over the episode (sampled steps)"),
    _e("success_rate", "float64", "", "steps solved, within the profile's violation and suboptimality",
       history=True, report="accurate steps", fmt=".2f"),
    _e("quality_steps", "int64", description="steps with a reference solve"),
    _e("ref_failures", "int64", description="steps whose reference solve failed (nothing measured against it)"),
    _e("quality_time_s", "float64", "s", "the quality checks' own time (off the clock)"),
    # time
    _e("build_time_s", "float64", "s", "Backend.setup", report="build"),
    _e("first_solve_time_s", "float64", "s", history=True, report="first solve"),
    _e("solve_time_median_s", "float64", "s", "over steady steps", history=True, report="median step"),
    _e("solve_time_median_low_s", "float64", "s", "the median's 95 % interval, lower end (order statistics)",
       history=True),
    _e("solve_time_median_high_s", "float64", "s", "the median's 95 % interval, upper end", history=True),
    _e("solve_time_p95_s", "float64", "s", "over steady steps", history=True, report="p95 step"),
    _e("solve_time_max_s", "float64", "s", "over steady steps"),
    _e("solve_time_total_s", "float64", "s"),
    _e("solver_iterations_mean", "float64", "", "where the solver reports iterations", history=True,
       report="iterations (mean)"),
    _e("solver_iterations_max", "int64"),
    _e("solver_failures", "int64", description="steps whose solver reported no success", report="solver failures"),
    _e("first_failed_step", "int64"),
    _e("deadline_misses", "int64", description="steps whose solve took longer than dt", history=True,
       report="deadline misses"),
    _e("budget_misses", "int64",
       description="steps whose answer missed the budget and was not applied (-1: no budget)",
       report="budget misses"),
    _e("longest_miss_streak", "int64", description="the most budget misses in a row (-1: no budget)"),
    _e("loop_time_s", "float64", "s"),
    _e("overhead_per_step_s", "float64", "s", "loop wall time minus solve times, per step"),
    _e("wall_time_s", "float64", "s", "the whole episode in its worker"),
    _e("message", "string", description="why a crashed or timed-out episode ended"),
    # steps
    _s("episode_id", "string"),
    _s("scenario", "string"),
    _s("variant", "string"),
    _s("solver", "string"),
    _s("step", "int64"),
    _s("steady", "bool", description="not the episode's first solve (which is reported apart)"),
    _s("t", "float64", "s"),
    _s("error", "float64", "m", "||x - goal||_2 before the step"),
    _s("clearance", "float64", "m", "smallest clearance over the step's plant path"),
    _s("solve_time_s", "float64", "s", "wall time of the Backend.solve call"),
    _s("prepare_time_s", "float64", "s", "inside the call, building the solver's inputs"),
    _s("inner_time_s", "float64", "s", "inside the call, inside the solver library"),
    _s("reported_time_s", "float64", "s", "the solver's own time as its wrapper reports it"),
    _s("sqp_iterations", "float64", "", "SQP iterations of the step"),
    _s("solver_iterations", "int64", description="-1 where the solver does not report them"),
    _s("solver_status", "string", description="the step-status vocabulary (solvers/base.py)"),
    _s("solver_ok", "bool", description="the solver reported success"),
    _s("native_status", "string", description="the solver's own status"),
    _s("plan_cost", "float64", "", "objective value of the returned plan, as the backend reports it"),
    _s("u0_violation", "float64", "", "how far the returned control was out of bounds before clipping"),
    _s("applied", "string",
       description="under a budget: answer, iterate, previous-plan, hold, or none (the miss that ended the loop)"),
    _s("budget_miss", "bool", description="under a budget: the answer came too late and was not applied"),
    _s("dyn_gap", "float64", "", "largest dynamics gap of the plan (exact NLP)"),
    _s("u_violation", "float64"), _s("x_violation", "float64"), _s("obs_violation", "float64", "m"),
    _s("violation", "float64", "", "the largest of the four"),
    _s("objective", "float64", "", "the plan's objective on the exact NLP"),
    _s("ref_objective", "float64", "", "the reference solve's objective (sampled steps)"),
    _s("suboptimality", "float64", "", "(objective - ref) / max(|ref|, 0.01)"),
    _s("u0_deviation", "float64", "", "|u0 - u0_ref|_inf"),
    _s("success", "bool", description="solved, within the profile's tolerances"),
    _s("quality_sampled", "bool", description="a reference solve was made at this step"),
    _s("ref_status", "string", description="the step's reference solve: solved, solved-cold (from the cold start "
                                           "only), failed, or empty (none made)"),
)

# Step columns renamed since version 0.1.0 (runs made before are read under the new names).
RENAMED = {"time_solve_s": "inner_time_s", "time_prepare_s": "prepare_time_s", "qp_own_time_s": "reported_time_s"}
RESULT_KEY = ["scenario", "variant", "solver", "episode_id"]
STEP_KEY = ["scenario", "variant", "solver", "episode_id", "step"]


def columns(level: str) -> list[Column]:
    """The declared columns of one level, in order."""
    return [c for c in COLUMNS if c.level == level]


def dtypes(level: str) -> dict[str, str]:
    """Column name -> dtype for one level."""
    return {c.name: c.dtype for c in columns(level)}


def by_name(level: str) -> dict[str, Column]:
    """Column name -> Column for one level."""
    return {c.name: c for c in columns(level)}


def history_columns() -> list[Column]:
    """Episode columns the history database keeps, after the identity columns."""
    return [c for c in columns(EPISODE) if c.history and c.name not in ("scenario", "variant", "solver")]


def report_columns() -> dict[str, tuple[str, str, str]]:
    """Episode column -> (report label, unit, format), in order (plain data for the report layer)."""
    return {c.name: (c.report, c.unit, c.fmt) for c in columns(EPISODE) if c.report}


def units() -> dict[str, str]:
    """Column name -> unit, for every declared column with one."""
    return {c.name: c.unit for c in COLUMNS if c.unit}


def rules() -> list[Column]:
    """Episode columns with a regression rule, in order."""
    return [c for c in columns(EPISODE) if c.rule is not None]


def conform(df: pd.DataFrame, level: str) -> pd.DataFrame:
    """Give ``df`` every declared column of ``level`` with its dtype; keep other columns after them.

    Missing columns get the dtype's default; ``failed`` and ``steady`` are derived where a run
    made by an older version lacks them.
    """
    df = df.rename(columns={k: v for k, v in RENAMED.items() if k in df and v not in df})
    if level == EPISODE and "failed" not in df and "status" in df:
        df["failed"] = df.status.isin([str(s) for s in FAILURES])
    if level == EPISODE and "succeeded" not in df and "status" in df:  # a run judged before the verdict rules
        df["succeeded"] = df.status == Status.CONVERGED
    if level == EPISODE and "reference_solved" not in df and "reference_status" in df:
        df["reference_solved"] = df.reference_status == Status.CONVERGED
    if level == STEP and "steady" not in df and "step" in df:
        df["steady"] = df.step > 0
    if level == STEP and "solver_ok" not in df and "solver_status" in df:
        df["solver_ok"] = df.solver_status.isin([str(s) for s in SUCCESS])
    declared = dtypes(level)
    for col, dtype in declared.items():
        if dtype == "list":
            continue
        if col not in df:
            if level == STEP and col not in STEP_KEY:
                continue  # optional step columns (route-specific figures) stay absent
            df[col] = DEFAULTS[dtype]
        df[col] = df[col].fillna(DEFAULTS[dtype]).astype(dtype) if dtype != "float64" else df[col].astype(dtype)
    first = [c for c in declared if c in df]
    return df[[*first, *[c for c in df.columns if c not in declared]]]


INT64_RANGE = (-(2**63), 2**63 - 1)
# step figures a backend may add through StepResult.extra (the harness writes every other step column)
ROUTE_FIGURES = ("reported_time_s", "sqp_iterations")


def shown(value: Any) -> str:
    """``value`` as an error message shows it: its repr, cut at 40 characters."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _bad(value: Any, dtype: str | None) -> str:
    """Why ``value`` cannot be stored in a column of ``dtype`` (``None``: undeclared), or empty."""
    if value is None:
        return ""
    if dtype == "string":
        if not isinstance(value, str):
            return f"expected text, got {type(value).__name__}"
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            return "not UTF-8 text"
        return ""
    if dtype == "bool":
        return "" if isinstance(value, (bool, np.bool_)) else f"expected true or false, got {type(value).__name__}"
    if dtype == "int64":
        if isinstance(value, (float, np.floating)) and math.isnan(value):
            return ""  # missing
        if isinstance(value, (float, np.floating)) and math.isfinite(value) and value == int(value):
            value = int(value)
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            got = shown(value) if isinstance(value, float) else type(value).__name__
            return f"expected an integer, got {got}"
        return "" if INT64_RANGE[0] <= int(value) <= INT64_RANGE[1] else "outside the 64-bit integer range"
    if dtype == "float64":
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
            return f"expected a number, got {type(value).__name__}"
        try:
            float(value)
        except OverflowError:
            return "too large for a 64-bit float"
        return ""
    if dtype == "list" or isinstance(value, np.ndarray):  # a plan's predicted states
        array = np.asarray(value)
        return "" if array.dtype.kind in "fiub" else f"expected numbers, got {array.dtype}"
    if isinstance(value, str):  # an undeclared column (a plugin's figure): a scalar
        return _bad(value, "string")
    if isinstance(value, (bool, np.bool_)):
        return ""
    return _bad(value, "float64")


def unstorable(row: dict[str, Any], level: str) -> str:
    """Why ``row`` cannot be stored as a row of ``level`` (its first bad column and value), or empty.

    What the parent would otherwise find only when it writes the batch (``conform``, parquet),
    checked in the worker, where the episode can still be recorded as ``crashed``.
    """
    declared = _declared(level)
    for key, value in row.items():
        if not isinstance(key, str):
            return f"column {shown(key)}: not a name"
        want, kind = declared.get(key), type(value)
        if value is None or (kind is float and want in (None, "float64")) \
                or (kind is bool and want in (None, "bool")) \
                or (kind is str and want == "string" and value.isascii()) \
                or (kind is int and want == "int64" and INT64_RANGE[0] <= value <= INT64_RANGE[1]):
            continue  # the common cases, settled without the general check (a step has some 40 columns)
        why = _bad(value, want)
        if why:
            return f"{key} = {shown(value)}: {why}"
    return ""


@functools.cache
def _declared(level: str) -> dict[str, str]:
    """``dtypes(level)``, made once per process (``unstorable`` asks for it at every row; do not change it)."""
    return dtypes(level)
