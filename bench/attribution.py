"""Outcomes attributed: each episode of a referenced scenario beside the reference's outcome.

A certified (or referenced) scenario carries the outcome of the reference controller
(``bench/certify.py``). An episode that did not succeed is a **solver** failure when the
reference solved the scenario and a **formulation** failure when it did not either; the
report's scoreboard and ``mpcbench compare`` count them apart.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

STEPS_SLACK_ABS, STEPS_SLACK_REL = 2, 0.1  # "more steps" than the reference: beyond max(2, 10 %)


def attribute(reference: dict[str, Any], row: dict[str, Any]) -> dict[str, Any]:
    """An episode beside its scenario's reference outcome (empty columns without one).

    ``vs_reference``: ``worse`` (did not converge, collided, failed, or took more than
    max(2, 10 %) more steps), ``better`` (converged where the reference did not, or in that
    many fewer steps) or ``same``; ``steps_vs_reference``: steps minus the reference's (both
    converged); ``failure_kind``: for an episode that did not succeed, ``solver`` when the
    reference solved the scenario, ``formulation`` when it did not either.
    """
    if not reference:
        return {"vs_reference": "", "reference_status": "", "steps_vs_reference": float("nan"), "failure_kind": ""}
    ok, ref_ok = row.get("status") == "converged", reference.get("status") == "converged"
    delta = float(row["steps"] - reference["steps"]) if ok and ref_ok else float("nan")
    slack = max(STEPS_SLACK_ABS, STEPS_SLACK_REL * float(reference.get("steps") or 0))
    if ok != ref_ok:
        verdict = "better" if ok else "worse"
    elif ok and abs(delta) > slack:
        verdict = "worse" if delta > 0 else "better"
    else:
        verdict = "same"
    kind = "" if ok else ("solver" if ref_ok else "formulation")
    return {"vs_reference": verdict, "reference_status": str(reference.get("status", "")),
            "steps_vs_reference": delta, "failure_kind": kind}


def summary(results: pd.DataFrame) -> pd.DataFrame:
    """Per backend, over its episodes of referenced scenarios: failures by kind, agreement with the reference.

    Empty when no episode has a reference.
    """
    if "vs_reference" not in results:
        return pd.DataFrame()
    ref = results[results.vs_reference.fillna("") != ""]
    rows = []
    for solver, eps in ref.groupby("solver", sort=False):
        solved = eps.reference_status == "converged"
        n_solved = int(solved.sum())
        delta = eps.steps_vs_reference.dropna()
        rows.append({
            "backend": solver,
            "episodes": len(eps),
            "reference solved": n_solved,
            "solver failures": int((eps.failure_kind == "solver").sum()),
            "solver failures [%]": 100.0 * float((eps.failure_kind == "solver").sum()) / n_solved
            if n_solved else np.nan,
            "formulation failures": int((eps.failure_kind == "formulation").sum()),
            "same [%]": 100.0 * float((eps.vs_reference == "same").mean()),
            "worse": int((eps.vs_reference == "worse").sum()),
            "better": int((eps.vs_reference == "better").sum()),
            "steps vs reference (median)": float(delta.median()) if len(delta) else np.nan,
        })
    return pd.DataFrame(rows)

