"""Run a grid into a folder: checks before anything is written, isolation, incremental results, resume."""

from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from bench import store
from bench.jobs import EpisodeSpec, Result
from bench.pool import LocalPool, run_dask


# -- running a grid into a folder: isolation, incremental results, resume -------------------
class RunFolderError(ValueError):
    """An output folder that cannot take this run."""


@dataclass(frozen=True)
class RunOptions:
    """How a grid is executed."""

    jobs: int = os.cpu_count() or 1
    executor: str = "local"
    scheduler: str | None = None
    episode_timeout: float = 300.0
    resume: bool = False
    overwrite: bool = False


def grid_id(specs: list[EpisodeSpec]) -> str:
    """Identity of a grid: the hash of its sorted episode ids."""
    return hashlib.sha256("\n".join(sorted(s.id for s in specs)).encode()).hexdigest()[:16]


def prepare(out: Path, specs: list[EpisodeSpec], opts: RunOptions) -> list[EpisodeSpec]:
    """Check ``out`` can take this grid and return the episodes still to run. Writes nothing."""
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"out = '{out}': exists and is not a folder")
    if opts.executor == "dask" and not opts.scheduler:
        raise RunFolderError("scheduler: --executor dask needs --scheduler ADDRESS")
    ids = {s.id for s in specs}
    if len(ids) != len(specs):
        raise RunFolderError("grid: the same episode appears twice (a scenario listed twice?)")
    marker = out / store.GRID
    if opts.overwrite:
        return specs
    if marker.is_file():
        held = json.loads(marker.read_text())
        if held.get("grid") != grid_id(specs):
            raise RunFolderError(f"out = '{out}': holds the results of a different grid "
                                 f"({held.get('episodes', '?')} episodes); choose another folder or pass "
                                 "--overwrite")
        done = store.done_ids(out) & ids
        if not opts.resume:
            raise RunFolderError(f"out = '{out}': already holds this grid ({len(done)} of {len(specs)} episodes "
                                 "done); pass --resume to finish it or --overwrite to start again")
        return [s for s in specs if s.id not in done]
    if (out / store.RESULTS).exists():
        raise RunFolderError(f"out = '{out}': already holds a run; choose another folder or pass --overwrite")
    return specs


def run_grid(specs: list[EpisodeSpec], todo: list[EpisodeSpec], out: Path, opts: RunOptions,
             quiet: bool = False) -> None:
    """Run ``todo`` (a subset of ``specs``) into ``out``, writing each episode as it finishes."""
    from tqdm import tqdm

    if opts.overwrite:
        store.clear_run(out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in (out / store.PARTS).glob(".*.tmp"):  # a write cut short by a kill; never a result
        stale.unlink(missing_ok=True)
    if not (out / store.GRID).is_file():
        store.write_json(out / store.GRID, {"grid": grid_id(specs), "episodes": len(specs),
                                            "ids": sorted(s.id for s in specs)})
    failures = 0
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), disable=quiet, unit="ep",
               dynamic_ncols=True, file=sys.stderr)

    def on_result(result: Result) -> None:
        nonlocal failures
        row, steps = result
        store.write_part(out, row, steps)
        failures += bool(row.get("failed"))
        bar.set_postfix_str(f"failures {failures}", refresh=False)
        bar.update(1)

    try:
        if opts.executor == "dask":
            assert opts.scheduler is not None  # checked by prepare()
            run_dask(todo, opts.scheduler, opts.episode_timeout, on_result)
        else:
            LocalPool(opts.jobs, opts.episode_timeout).run(todo, on_result)
    finally:
        bar.close()
