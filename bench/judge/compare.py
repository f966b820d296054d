"""Compare two runs: quality regressions, speed ratios with confidence intervals, a verdict.

Episodes are paired by ``config_key`` (configuration and backend, not the mpcbench version);
what is left is paired by (scenario, variant, solver), and the configuration fields that
differ are listed; then by the same with the variant's ``profile=`` and ``warm_start=`` parts
left out (the columns hold them: a run at another ``--profile`` pairs across it, the profile
listed as a change); what is left then is paired by configuration alone, names left out,
so a renamed scenario still meets itself. ``match`` keeps to one of the two ways: ``label``
(names only) or ``config`` (configuration only). Quality regressions always fail; which
change of which column is one is the column's rule in ``bench/record/schema.py``. A slowdown
fails only when the whole bootstrap confidence interval of the ratio of median per-step
solve times lies beyond the tolerance, so machine noise does not fail a build.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from mpcbench.bench.judge import attribution
from mpcbench.bench.record import schema, store
from mpcbench.bench.record.store import Run
from mpcbench.reports.document import plural

LABEL = ["scenario", "variant", "solver"]
AXES = ("profile", "warm_start")  # columns of their own: a run at another profile pairs across it
BARE = ["scenario", "bare_variant", "solver"]


def _bare(variant: pd.Series) -> pd.Series:
    """The variant without its ``profile=`` and ``warm_start=`` parts (the columns hold them)."""
    pattern = r"(?:^|,)(?:" + "|".join(AXES) + r")=[^,]*"
    return variant.fillna("").str.replace(pattern, "", regex=True).str.strip(",")
BOOTSTRAP = 2000
MATCHES = ("auto", "label", "config")
# not what a scenario is
NAMES = ("name", "variant", "description", "figure", "assumptions", "controls", "track_path")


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
    attribution: pd.DataFrame = field(default_factory=pd.DataFrame)

    @property
    def speed_regressions(self) -> pd.DataFrame:
        """Pairs whose whole confidence interval is slower than the tolerance."""
        return self.speed[self.speed.verdict == "slower"] if not self.speed.empty else self.speed

    @property
    def failed(self) -> bool:
        """Whether anything regressed that should fail the build."""
        return bool(len(self.regressions)) or (self.fail_on_speed and bool(len(self.speed_regressions)))


def _label(row: pd.Series) -> str:
    name = f"{row.scenario}[{row.variant}]" if row.variant else str(row.scenario)
    if str(row.get("matched_by", "")) == "config, renamed":
        new = f"{row.scenario_new}[{row.variant_new}]" if row.variant_new else str(row.scenario_new)
        name = f"{name} (now {new})" if new != name else name
    return f"{name} {row.solver}"


def _content_key(results: pd.DataFrame, meta: dict[str, Any]) -> pd.Series:
    """Per episode, a hash of its configuration without names (run.json's record) and its backend."""
    configs = meta.get("scenarios", {})
    keys = []
    for r in results.itertuples():
        label = f"{r.scenario}[{r.variant}]" if r.variant else str(r.scenario)
        cfg = configs.get(label)
        if cfg is None:
            keys.append(f"unknown:{r.config_key}")
            continue
        blob = json.dumps({"config": {k: v for k, v in cfg.items() if k not in NAMES}, "solver": r.solver},
                          sort_keys=True, default=str)
        keys.append(hashlib.sha256(blob.encode()).hexdigest()[:16])
    return pd.Series(keys, index=results.index, dtype="string")


def pair(base: pd.DataFrame, new: pd.DataFrame, match: str = "auto", base_meta: dict[str, Any] | None = None,
         new_meta: dict[str, Any] | None = None) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """Matched episodes (columns suffixed _base/_new, ``matched_by``) and the episodes only in one run."""
    if match not in MATCHES:
        raise CompareError(f"match = {match!r}: expected one of {', '.join(MATCHES)}")
    b, n = base.copy(), new.copy()
    for df in (b, n):
        if "config_key" not in df or (df.config_key == "").all():
            df["config_key"] = df.episode_id
    b["content_key"] = _content_key(b, base_meta or {})
    n["content_key"] = _content_key(n, new_meta or {})
    b["bare_variant"], n["bare_variant"] = _bare(b.variant), _bare(n.variant)
    found = []
    ways: dict[str, list[tuple[list[str], str]]] = {
        "auto": [(["config_key"], "config"), (LABEL, "label"), (BARE, "label, across profile or warm start"),
                 (["content_key"], "config, renamed")],
        "label": [(LABEL, "label"), (BARE, "label, across profile or warm start")],
        "config": [(["config_key"], "config"), (["content_key"], "config, renamed")]}
    for cols, how in ways[match]:
        if b.empty or n.empty:
            break
        # one episode may pair once: a key shared by several episodes in a run is left unpaired
        b1 = b[~b.duplicated(cols, keep=False)]
        n1 = n[~n.duplicated(cols, keep=False)]
        got = b1.merge(n1, on=cols, suffixes=("_base", "_new"))
        if got.empty:
            continue
        for col in [*LABEL, "bare_variant"]:
            if col not in cols:
                got[col] = got[f"{col}_base"]
        got["matched_by"] = how
        found.append(got)
        b = b[~b.episode_id.isin(got.episode_id_base)]
        n = n[~n.episode_id.isin(got.episode_id_new)]
    pairs = pd.concat(found, ignore_index=True) if found else pd.DataFrame()
    return pairs, b.reset_index(drop=True), n.reset_index(drop=True)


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
    return _one_line_each(worse), _one_line_each(better)


def _one_line_each(found: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Findings that show the same change of one episode as one line, their kinds joined.

    A status that got worse is also an episode that no longer converges: one regression.
    """
    merged: dict[tuple[str, str, str], dict[str, Any]] = {}
    for f in found:
        key = (f["episode"], str(f["base"]), str(f["new"]))
        if key in merged:
            merged[key]["kind"] += f", {f['kind']}"
        else:
            merged[key] = dict(f)
    return list(merged.values())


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
                     "ci_low": lo, "ci_high": hi, "verdict": verdict,
                     "detectable": detectable(ratio, lo, tol.time)})
    return pd.DataFrame(rows, columns=["scenario", "variant", "solver", "base_ms", "new_ms", "ratio",
                                       "ci_low", "ci_high", "verdict", "detectable"])


def detectable(ratio: float, low: float, tolerance: float) -> float:
    """The smallest slowdown this pair's noise would have let ``compare`` see, as a fraction.

    A pair is ``slower`` when its interval's low end passes 1 + tolerance. At the same noise
    (an interval as wide, relative to its ratio) a true ratio r puts that end at
    r * low / ratio: the smallest r flagged is (1 + tolerance) * ratio / low.
    """
    return (1 + tolerance) * ratio / low - 1 if low > 0 else float("nan")


def detectable_by_backend(speed: pd.DataFrame) -> pd.DataFrame:
    """Per backend, the smallest slowdown its pairs could have shown (their median), and over how many pairs."""
    if speed.empty:
        return pd.DataFrame(columns=["solver", "detectable", "pairs"])
    g = speed.groupby("solver", sort=True).detectable
    return pd.DataFrame({"detectable": g.median(), "pairs": g.size()}).reset_index()


def _config_changes(pairs: pd.DataFrame, base: Run, new: Run) -> pd.DataFrame:
    rows = []
    cb, cn = base.meta.get("scenarios", {}), new.meta.get("scenarios", {})
    for _, r in pairs[pairs.matched_by.str.startswith("label")].iterrows():
        vb, vn = (r.get("variant_base", r.variant), r.get("variant_new", r.variant))
        a = _flatten(cb.get(f"{r.scenario}[{vb}]" if vb else r.scenario, {}))
        b = _flatten(cn.get(f"{r.scenario}[{vn}]" if vn else r.scenario, {}))
        for axis in AXES:  # the episodes' own columns (a scenario's config may leave a default out)
            if f"{axis}_base" in r and f"{axis}_new" in r:
                a[axis], b[axis] = str(r[f"{axis}_base"]), str(r[f"{axis}_new"])
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key) and key.split(".")[0] not in NAMES[2:]:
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


def compare(base: Run, new: Run, tol: Tolerances | None = None, fail_on_speed: bool = True,
            match: str = "auto") -> Comparison:
    """Compare ``new`` against ``base``; ``match`` says how episodes are paired (see the module)."""
    tol = tol or Tolerances()
    # in today's schema whatever made them (older versions, hand-built tables)
    base = Run(store.results_frame(base.results), store.steps_frame(base.steps), base.meta, base.tables)
    new = Run(store.results_frame(new.results), store.steps_frame(new.steps), new.meta, new.tables)
    pairs, only_b, only_n = pair(base.results, new.results, match, base.meta, new.meta)
    if pairs.empty:
        hint = "" if match == "auto" else " (try --match auto)"
        raise CompareError(f"runs = base, new: no episode in common, by {match} matching{hint}: "
                           "different grids?")
    worse, better = _quality(pairs)
    cols = ["episode", "kind", "base", "new"]
    return Comparison(
        pairs=pairs, only_base=only_b, only_new=only_n,
        regressions=pd.DataFrame(worse, columns=cols), improvements=pd.DataFrame(better, columns=cols),
        speed=_speed(pairs, base, new, tol), config_changes=_config_changes(pairs, base, new),
        warnings=_environment_warnings(base, new), fail_on_speed=fail_on_speed,
        attribution=_attribution(base.results, new.results),
    )


def _attribution(base: pd.DataFrame, new: pd.DataFrame) -> pd.DataFrame:
    """Per backend, solver-attributable failures and agreement with the reference in each run.

    The same attribution as the report's (``bench/judge/attribution.py``); empty when neither run
    has referenced scenarios.
    """
    b, n = attribution.summary(base), attribution.summary(new)
    if b.empty and n.empty:
        return pd.DataFrame()
    keep = ["backend", "episodes", "solver failures", "formulation failures", "same [%]"]
    b = b[keep] if not b.empty else pd.DataFrame(columns=keep)
    n = n[keep] if not n.empty else pd.DataFrame(columns=keep)
    return b.merge(n, on="backend", how="outer", suffixes=(" base", " new"))


def verdict_lines(c: Comparison) -> list[str]:
    """The short verdict printed by the CLI."""
    renamed = int((c.pairs.matched_by == "config, renamed").sum()) if "matched_by" in c.pairs else 0
    across = int(c.pairs.matched_by.str.startswith("label, across").sum()) if "matched_by" in c.pairs else 0
    lines = [f"compared {plural(len(c.pairs), 'episode')} ({len(c.only_base)} only in base, "
             f"{len(c.only_new)} only in new" + (f", {renamed} paired by configuration across a rename"
                                                 if renamed else "")
             + (f", {across} paired across a profile or warm start: see the configuration changes"
                if across else "") + ")"]
    lines += [f"warning: {w}" for w in c.warnings]
    if not c.attribution.empty:
        total = c.attribution.fillna(0)
        lines.append(f"solver-attributable failures: {int(total['solver failures base'].sum())} in base, "
                     f"{int(total['solver failures new'].sum())} in new (formulation failures: "
                     f"{int(total['formulation failures base'].sum())}, "
                     f"{int(total['formulation failures new'].sum())})")
    for _, r in c.regressions.iterrows():
        lines.append(f"REGRESSION {r.episode}: {r.kind} ({r.base} -> {r.new})")
    found = detectable_by_backend(c.speed)
    if not found.empty:
        lines.append("smallest slowdown detectable at this noise: " + ", ".join(
            f"{r.solver} {r.detectable * 100:.0f} %" for r in found.itertuples()))
    for _, r in c.speed_regressions.iterrows():
        tag = "SLOWER" if c.fail_on_speed else "slower (not failing)"
        where = f"{r.scenario}[{r.variant}]" if r.variant else str(r.scenario)
        lines.append(f"{tag} {where} {r.solver}: x{r.ratio:.2f} [{r.ci_low:.2f}, {r.ci_high:.2f}]")
    lines.append("verdict: " + ("REGRESSED" if c.failed else "no regression"))
    return lines
