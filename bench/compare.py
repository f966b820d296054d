"""Compare two runs: quality regressions, speed ratios with confidence intervals, a verdict.

Episodes are paired by ``config_key`` (configuration and backend, not the mpcbench version);
what is left is paired by (scenario, variant, solver), and the configuration fields that
differ are listed. Quality regressions always fail; which change of which column is one is
the column's rule in ``bench/schema.py``. A slowdown fails only when the whole
bootstrap confidence interval of the ratio of median per-step solve times lies beyond the
tolerance, so machine noise does not fail a build.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.bench import schema, store
from mpcbench.bench.store import Run

LABEL = ["scenario", "variant", "solver"]
BOOTSTRAP = 2000


class CompareError(ValueError):
    """Two runs that cannot be compared."""


@dataclass(frozen=True)
class Tolerances:
    """How much slower a backend may get before it counts as a regression (quality: the schema's rules)."""

    time: float = 0.10  # relative, on the ratio of median step times


@dataclass
class Comparison:
    """Everything ``mpcbench compare`` reports."""

    pairs: pd.DataFrame
    only_base: pd.DataFrame
    only_new: pd.DataFrame
    regressions: pd.DataFrame
    improvements: pd.DataFrame
    speed: pd.DataFrame
    config_changes: pd.DataFrame
    warnings: list[str] = field(default_factory=list)
    fail_on_speed: bool = True

    @property
    def speed_regressions(self) -> pd.DataFrame:
        """Pairs whose whole confidence interval is slower than the tolerance."""
        return self.speed[self.speed.verdict == "slower"] if not self.speed.empty else self.speed

    @property
    def failed(self) -> bool:
        """Whether anything regressed that should fail the build."""
        return bool(len(self.regressions)) or (self.fail_on_speed and bool(len(self.speed_regressions)))


def _label(row: pd.Series) -> str:
    return f"{row.scenario}[{row.variant}] {row.solver}" if row.variant else f"{row.scenario} {row.solver}"


def pair(base: pd.DataFrame, new: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Matched episodes (columns suffixed _base/_new) and the episodes only in one run."""
    b, n = base.copy(), new.copy()
    for df in (b, n):
        if "config_key" not in df or (df.config_key == "").all():
            df["config_key"] = df.episode_id
    by_key = b.merge(n, on="config_key", suffixes=("_base", "_new"))
    for col in LABEL:
        by_key[col] = by_key[f"{col}_base"]
    rest_b = b[~b.config_key.isin(by_key.config_key)]
    rest_n = n[~n.config_key.isin(by_key.config_key)]
    by_label = rest_b.merge(rest_n, on=LABEL, suffixes=("_base", "_new"))
    by_label["matched_by"] = "label"
    by_key["matched_by"] = "config"
    pairs = pd.concat([by_key, by_label], ignore_index=True)
    only_b = rest_b[~rest_b.set_index(LABEL).index.isin(by_label.set_index(LABEL).index)]
    only_n = rest_n[~rest_n.set_index(LABEL).index.isin(by_label.set_index(LABEL).index)]
    return pairs, only_b.reset_index(drop=True), only_n.reset_index(drop=True)


def _quality(pairs: pd.DataFrame) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Every schema rule applied to every pair; a column one of the runs lacks is not judged."""
    worse: list[dict[str, Any]] = []
    better: list[dict[str, Any]] = []
    rules = [c for c in schema.rules() if f"{c.name}_base" in pairs and f"{c.name}_new" in pairs]
    by_name = schema.by_name(schema.EPISODE)
    for _, r in pairs.iterrows():
        both_converged = bool(r.converged_base) and bool(r.converged_new)
        for col in rules:
            rule = col.rule
            assert rule is not None
            if isinstance(rule, schema.Threshold) and rule.converged_only and not both_converged:
                continue
            b, n = r[f"{col.name}_base"], r[f"{col.name}_new"]
            verdict, tol = rule.judge(b, n, integer=col.dtype == "int64")
            if verdict == 0:
                continue
            shown_col = by_name.get(col.shown_by, col)
            shown = (r[f"{shown_col.name}_base"], r[f"{shown_col.name}_new"])
            if shown_col.fmt:
                shown = (format(shown[0], shown_col.fmt), format(shown[1], shown_col.fmt))
            label = (rule.worse if verdict > 0 else rule.better or "").format(tol=tol)
            (worse if verdict > 0 else better).append(
                {"episode": _label(r), "kind": label, "base": shown[0], "new": shown[1]})
    return worse, better


def _samples(steps: pd.DataFrame, episode: str) -> np.ndarray:
    sub = steps[(steps.episode_id == episode) & steps.steady]
    return sub.solve_time_s.to_numpy(dtype=float)


def ratio_interval(base: np.ndarray, new: np.ndarray, rng: np.random.Generator,
                   reps: int = BOOTSTRAP) -> tuple[float, float, float]:
    """Ratio of medians new/base and its 95 % percentile-bootstrap interval."""
    ratio = float(np.median(new) / np.median(base))
    rb = np.median(rng.choice(base, size=(reps, base.size)), axis=1)
    rn = np.median(rng.choice(new, size=(reps, new.size)), axis=1)
    lo, hi = np.percentile(rn / rb, [2.5, 97.5])
    return ratio, float(lo), float(hi)


def _speed(pairs: pd.DataFrame, base: Run, new: Run, tol: Tolerances) -> pd.DataFrame:
    rng = np.random.default_rng(0)  # deterministic intervals: the same inputs, the same verdict
    rows = []
    for _, r in pairs.iterrows():
        sb, sn = _samples(base.steps, r.episode_id_base), _samples(new.steps, r.episode_id_new)
        if sb.size < 3 or sn.size < 3:
            continue
        ratio, lo, hi = ratio_interval(sb, sn, rng)
        verdict = "slower" if lo > 1 + tol.time else "faster" if hi < 1 / (1 + tol.time) else "same"
        rows.append({"scenario": r.scenario, "variant": r.variant, "solver": r.solver,
                     "base_ms": np.median(sb) * 1e3, "new_ms": np.median(sn) * 1e3, "ratio": ratio,
                     "ci_low": lo, "ci_high": hi, "verdict": verdict})
    return pd.DataFrame(rows, columns=["scenario", "variant", "solver", "base_ms", "new_ms", "ratio",
                                       "ci_low", "ci_high", "verdict"])


def _config_changes(pairs: pd.DataFrame, base: Run, new: Run) -> pd.DataFrame:
    rows = []
    cb, cn = base.meta.get("scenarios", {}), new.meta.get("scenarios", {})
    for _, r in pairs[pairs.matched_by == "label"].iterrows():
        label = f"{r.scenario}[{r.variant}]" if r.variant else r.scenario
        a, b = _flatten(cb.get(label, {})), _flatten(cn.get(label, {}))
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key) and key not in ("assumptions", "description", "figure"):
                rows.append({"episode": _label(r), "field": key, "base": a.get(key), "new": b.get(key)})
    return pd.DataFrame(rows, columns=["episode", "field", "base", "new"])


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _flatten(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = str(v)
    return out


def _environment_warnings(base: Run, new: Run) -> list[str]:
    out = []
    mb, mn = base.meta.get("machine", {}), new.meta.get("machine", {})
    if mb.get("cpu") != mn.get("cpu") or mb.get("cores") != mn.get("cores"):
        out.append(f"different machines: {mb.get('cpu')} ({mb.get('cores')} cores) vs "
                   f"{mn.get('cpu')} ({mn.get('cores')} cores); speed ratios mean little")
    pb, pn = base.meta.get("packages", {}), new.meta.get("packages", {})
    changed = [f"{k} {pb.get(k, 'absent')} -> {pn.get(k, 'absent')}" for k in sorted(set(pb) | set(pn))
               if pb.get(k) != pn.get(k)]
    if changed:
        out.append("different package versions: " + ", ".join(changed))
    return out


def compare(base: Run, new: Run, tol: Tolerances | None = None, fail_on_speed: bool = True) -> Comparison:
    """Compare ``new`` against ``base``."""
    tol = tol or Tolerances()
    # in today's schema whatever made them (older versions, hand-built tables)
    base = Run(store.results_frame(base.results), store.steps_frame(base.steps), base.meta, base.tables)
    new = Run(store.results_frame(new.results), store.steps_frame(new.steps), new.meta, new.tables)
    pairs, only_b, only_n = pair(base.results, new.results)
    if pairs.empty:
        raise CompareError("runs = base, new: no episode in common (different grids?)")
    worse, better = _quality(pairs)
    cols = ["episode", "kind", "base", "new"]
    return Comparison(
        pairs=pairs, only_base=only_b, only_new=only_n,
        regressions=pd.DataFrame(worse, columns=cols), improvements=pd.DataFrame(better, columns=cols),
        speed=_speed(pairs, base, new, tol), config_changes=_config_changes(pairs, base, new),
        warnings=_environment_warnings(base, new), fail_on_speed=fail_on_speed,
    )


def verdict_lines(c: Comparison) -> list[str]:
    """The short verdict printed by the CLI."""
    lines = [f"compared {len(c.pairs)} episodes ({len(c.only_base)} only in base, "
             f"{len(c.only_new)} only in new)"]
    lines += [f"warning: {w}" for w in c.warnings]
    for _, r in c.regressions.iterrows():
        lines.append(f"REGRESSION {r.episode}: {r.kind} ({r.base} -> {r.new})")
    for _, r in c.speed_regressions.iterrows():
        tag = "SLOWER" if c.fail_on_speed else "slower (not failing)"
        lines.append(f"{tag} {r.scenario} {r.solver}: x{r.ratio:.2f} [{r.ci_low:.2f}, {r.ci_high:.2f}]")
    lines.append("verdict: " + ("REGRESSED" if c.failed else "no regression"))
    return lines
