"""Outcomes attributed and judged: each episode beside its scenario's reference closed loop.

The reference controller is ``REFERENCE_SOLVER`` under ``REFERENCE_PROFILE`` on the scenario's
own problem. A certified generator carries its outcome (``bench/execute/certify.py``); every other
scenario gets it in the worker, off the clock, once per scenario and worker (``bench/execute/jobs.py``).

An episode **succeeds** (``succeeded``) when the loop reached the goal with no collision beyond
tolerance (``status`` is ``converged``) and its closed loop is as good as the reference's: its
closed-loop cost within ``Rule.cost_ratio`` of the reference's and its control variation
within ``Rule.variation_ratio`` of it (plus ``Rule.variation_floor``: chattering shows here),
where the reference's loop reached the goal, and at least ``Rule.accurate_share`` of its steps
accurate (the quality checks' ``success_rate``). The
thresholds are declared once per tolerance profile (``RULES``) and printed in the report.
``lacks`` says, for an episode that did not succeed, the first thing it lacks.

An episode that did not succeed is a **formulation** failure when its outcome is one the
reference shares (neither reached the goal cleanly: a corner cut every exact backend makes)
and a **solver** failure otherwise: the reference did, or the episode reached the goal cleanly
but lacks accuracy, cost or smoothness.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.bench.record.status import Status

STEPS_SLACK_ABS, STEPS_SLACK_REL = 2, 0.1  # "more steps" than the reference: beyond max(2, 10 %)
REFERENCE_SOLVER = "ipopt-ms"
REFERENCE_PROFILE = "high-accuracy"
REFERENCE_NAME = f"{REFERENCE_SOLVER}, {REFERENCE_PROFILE} profile"
OUTCOME = ("status", "termination", "steps", "final_error", "min_clearance", "closed_loop_cost",
           "control_variation")


@dataclass(frozen=True)
class Rule:
    """What an episode's closed loop must be, beside the reference's, to succeed (per profile)."""

    cost_ratio: float  # closed-loop cost at most this times the reference's
    variation_ratio: float  # control variation at most this times the reference's ...
    variation_floor: float  # ... plus this (the reference's may be near zero)
    accurate_share: float  # at least this share of its steps accurate (measured steps only)

    def text(self) -> str:
        """The rule in words, for the report."""
        return (f"closed-loop cost <= {self.cost_ratio:g} x the reference's, control variation <= "
                f"{self.variation_ratio:g} x the reference's + {self.variation_floor:g}, accurate steps >= "
                f"{100 * self.accurate_share:.0f} %")


RULES = {"high-accuracy": Rule(1.01, 1.25, 0.05, 0.95), "default": Rule(1.05, 1.5, 0.1, 0.8),
         "low-accuracy": Rule(1.2, 2.0, 0.2, 0.5)}


def outcome(row: dict[str, Any]) -> dict[str, Any]:
    """The part of a reference episode's row a scenario keeps as its reference outcome."""
    out = {k: row.get(k) for k in OUTCOME}
    return {k: (float(v) if isinstance(v, float) else v) for k, v in out.items()}


def _num(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _reached(reference: dict[str, Any]) -> bool:
    """Whether the reference's loop reached the goal: its cost and control variation are then the yardstick.

    A millimetre corner cut (``status`` collision) does not change that.
    """
    return reference.get("termination", reference.get("status")) == Status.CONVERGED


def judge(reference: dict[str, Any], row: dict[str, Any]) -> tuple[bool, str]:
    """Whether the episode ``row`` succeeded beside ``reference`` (its outcome, or empty), and what it lacks."""
    status = str(row.get("status", ""))
    if status == Status.COLLISION:
        return False, f"a collision, {1e3 * _num(row.get('collision_depth')):.3g} mm cut"
    if status != Status.CONVERGED:
        return False, status or "no result"
    rule = RULES.get(str(row.get("profile", "")), RULES["default"])
    share = _num(row.get("success_rate"))
    if share < rule.accurate_share:  # NaN (not measured) passes: the report says accuracy was not judged
        return False, f"{100 * share:.0f} % of its steps are accurate"
    if not _reached(reference):
        return True, ""  # no closed loop to compare with: the reference's loop did not reach the goal
    cost, ref_cost = _num(row.get("closed_loop_cost")), _num(reference.get("closed_loop_cost"))
    if cost > rule.cost_ratio * ref_cost:
        return False, f"closed-loop cost {cost / ref_cost:.2f} x the reference's"
    var, ref_var = _num(row.get("control_variation")), _num(reference.get("control_variation"))
    if var > rule.variation_ratio * ref_var + rule.variation_floor:
        return False, f"control variation {var:.2g} against the reference's {ref_var:.2g}"
    return True, ""


def attribute(reference: dict[str, Any], row: dict[str, Any]) -> dict[str, Any]:
    """An episode beside its scenario's reference outcome (empty columns without one).

    ``vs_reference``: ``worse`` (did not converge, collided, failed, or took more than
    max(2, 10 %) more steps), ``better`` (converged where the reference did not, or in that
    many fewer steps) or ``same``; ``steps_vs_reference``: steps minus the reference's (both
    converged); ``failure_kind``: for an episode that did not succeed, ``formulation`` when
    neither it nor the reference converged cleanly, ``solver`` otherwise, empty when the
    reference gave no outcome (killed at its deadline, or crashed); ``succeeded`` and
    ``lacks`` from ``judge``.
    """
    succeeded, lacks = judge(reference, row)
    judged = {"succeeded": succeeded, "lacks": lacks}
    if not reference:
        return {"vs_reference": "", "reference_status": "", "reference_solved": False,
                "steps_vs_reference": math.nan, "cost_vs_reference": math.nan, "failure_kind": "", **judged}
    ok, ref_ok = row.get("status") == Status.CONVERGED, reference.get("status") == Status.CONVERGED
    delta = float(row["steps"] - reference["steps"]) if ok and ref_ok else float("nan")
    slack = max(STEPS_SLACK_ABS, STEPS_SLACK_REL * float(reference.get("steps") or 0))
    if ok != ref_ok:
        verdict = "better" if ok else "worse"
    elif ok and abs(delta) > slack:
        verdict = "worse" if delta > 0 else "better"
    else:
        verdict = "same"
    lost = Status.rank(str(reference.get("status", ""))) >= Status.TIMEOUT.severity  # gave no outcome
    # the formulation's only when the reference shares the outcome: an episode that reached the goal
    # cleanly but lacks accuracy, cost or smoothness lacks it on its own, whatever the reference did
    shared = not ref_ok and not ok
    kind = "" if succeeded or lost else ("formulation" if shared else "solver")
    reached = row.get("termination", row.get("status")) == Status.CONVERGED and _reached(reference)
    ratio = _num(row.get("closed_loop_cost")) / _num(reference.get("closed_loop_cost")) if reached else math.nan
    return {"vs_reference": verdict, "reference_status": str(reference.get("status", "")),
            "reference_solved": ref_ok, "steps_vs_reference": delta, "cost_vs_reference": ratio,
            "failure_kind": kind, **judged}


def summary(results: pd.DataFrame) -> pd.DataFrame:
    """Per backend, over its episodes of referenced scenarios: failures by kind, agreement with the reference.

    Empty when no episode has a reference.
    """
    if "vs_reference" not in results:
        return pd.DataFrame()
    ref = results[results.vs_reference.fillna("") != ""]
    rows = []
    for solver, eps in ref.groupby("solver", sort=False):
        solved = eps.reference_status == Status.CONVERGED
        n_solved = int(solved.sum())
        delta = eps.steps_vs_reference.dropna()
        rows.append({
            "backend": solver,
            "episodes": len(eps),
            "reference solved": n_solved,
            "solver failures": int((eps.failure_kind == "solver").sum()),
            "solver failures [%]": 100.0 * float((eps.failure_kind == "solver").mean()),
            "formulation failures": int((eps.failure_kind == "formulation").sum()),
            "same [%]": 100.0 * float((eps.vs_reference == "same").mean()),
            "worse": int((eps.vs_reference == "worse").sum()),
            "better": int((eps.vs_reference == "better").sum()),
            "steps vs reference (median)": float(delta.median()) if len(delta) else np.nan,
        })
    return pd.DataFrame(rows)

