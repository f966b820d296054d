"""Run a grid into a folder: checks before anything is written, isolation, incremental results, resume."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpcbench.bench.execute.jobs import EpisodeSpec, Result, Specs
from mpcbench.bench.execute.pool import LocalPool, run_dask
from mpcbench.bench.execute.progress import Progress
from mpcbench.bench.record import folder, ids, store

# -- running a grid into a folder: isolation, incremental results, resume -------------------
MAX_TIMEOUT_S = 7 * 24 * 3600.0  # the longest limit an episode (or an agree state) may be given
CONNECT_TIMEOUT_S = 10.0  # how long a Dask scheduler may take to answer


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
    shared_dir: str | None = None  # the run folder as the Dask workers see it: they store the episodes there
    source: str | None = None  # the fingerprint of what made the grid (``grid.json``; ``complete``)


def grid_id(specs: Sequence[EpisodeSpec]) -> str:
    """Identity of a grid: the hash of its sorted episode ids. Refuses a grid that holds an episode twice."""
    values = Specs.of(specs).ids
    distinct = ids.id_set(values)
    if len(distinct) != len(values):
        raise RunFolderError("grid: the same episode appears twice (a scenario listed twice?)")
    return ids.digest(distinct)


def _held_grid(out: Path) -> dict[str, Any] | None:
    """The folder's grid.json, or ``None`` when it is unreadable."""
    try:
        held = json.loads((out / store.GRID).read_text())
    except (OSError, ValueError):
        return None
    return held if isinstance(held, dict) and isinstance(held.get("grid"), str) else None


def grid_ids(out: Path, held: dict[str, Any] | None = None) -> ids.Ids | None:
    """The folder's grid's episode ids (an ``id_set``), or ``None`` when they cannot be read.

    ``held``: grid.json, when the caller has read it. The ids are in grid-ids.npy when
    grid.json names it, else in grid.json (as older versions wrote them).
    """
    held = held if held is not None else _held_grid(out)
    if held is None:
        return None
    if held.get("ids_file") != store.GRID_IDS:
        return ids.unpack(held)
    grid = store.read_ids(out / store.GRID_IDS)
    return grid if grid is not None and len(grid) == held.get("episodes") else None


def grid_set(out: Path, grid: str) -> ids.Ids | None:
    """The folder's grid's ids (grid-ids.npy), or ``None`` unless they hash to ``grid``."""
    held = _held_grid(out)
    values = grid_ids(out, held) if held is not None and held.get("grid") == grid else None
    return values if values is not None and ids.digest(values) == grid else None


def complete(out: Path, source: str | None) -> int | None:
    """The number of episodes, when ``out`` holds its whole grid, sealed, made from the same ``source``.

    So that ``--resume`` on a complete grid need not generate the grid again: ``source`` is a
    fingerprint of everything the episodes' ids come from (the CLI's ``grid_source``).
    """
    held = _held_grid(out) if source is not None and (out / store.GRID).is_file() else None
    if held is None or held.get("source") != source:
        return None
    grid = grid_ids(out, held)
    return len(grid) if grid is not None and folder.sealed(out, held["grid"], grid) else None


def prepare(out: Path, specs: Specs, grid: str, opts: RunOptions, scan: bool = True) -> Specs:
    """Check ``out`` can take the grid ``grid`` (``grid_id(specs)``) and return the episodes still to run.

    Writes nothing. Completeness is judged from the parts on disk (a part is done only when it
    reads whole), never from the consolidated tables. ``scan=False`` checks everything but
    reads no part (the caller will ask again, under the folder's lock) and returns every episode.
    """
    if str(out).strip() == "":
        raise RunFolderError("out = '': expected a folder")
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"out = '{out}': exists and is not a folder")
    if opts.executor == "dask" and not opts.scheduler:
        raise RunFolderError("scheduler: --executor dask needs --scheduler ADDRESS")
    if opts.shared_dir is not None and (opts.executor != "dask" or not str(opts.shared_dir).strip()):
        raise RunFolderError(f"shared-dir = {opts.shared_dir!r}: expected the run folder's path on the Dask "
                             "workers, with --executor dask")
    if opts.overwrite:
        try:
            folder.check_writable(out)
        except folder.FolderError as exc:
            raise RunFolderError(f"{exc}; --overwrite removes only mpcbench's own files") from None
        return specs
    if (out / store.GRID).is_file():
        held = _held_grid(out)
        if held is not None and held.get("grid") != grid:
            raise RunFolderError(f"out = '{out}': holds the results of a different grid "
                                 f"({held.get('episodes', '?')} episodes); choose another folder or pass "
                                 "--overwrite")
        if held is not None and opts.resume and not scan:
            return specs
        known = grid_set(out, grid) if held is not None else None  # the folder's grid-ids.npy, this grid's
        if known is None:  # unreadable (grid.json, or its ids): the specs' ids, held sorted
            known = ids.id_set(specs.ids)
        if held is None:
            strays = not np.isin(store.done_ids(store.batches(out)[0]), known).all()
            if not opts.resume or strays:
                raise RunFolderError(f"out = '{out}': its grid.json is unreadable; pass --overwrite to start "
                                     "again" + ("" if opts.resume else ", or --resume if it is this grid"))
        stored = store.stored(out, known)
        if not opts.resume:
            raise RunFolderError(f"out = '{out}': already holds this grid ({int(stored.sum())} of {len(specs)} "
                                 "episodes done); pass --resume to finish it or --overwrite to start again")
        if not scan:
            return specs
        return specs.at(_still_to_run(specs, known, stored))
    if (out / store.RESULTS).exists():
        raise RunFolderError(f"out = '{out}': already holds a run; choose another folder or pass --overwrite")
    try:
        folder.check_writable(out)
    except folder.FolderError as exc:
        raise RunFolderError(str(exc)) from None
    return specs


def _still_to_run(specs: Specs, known: ids.Ids, stored: np.ndarray) -> np.ndarray:
    """The positions of the episodes of ``specs`` that ``stored`` (a mask over ``known``, the grid's set) lacks."""
    return np.flatnonzero(~np.isin(specs.ids, known[stored]))


def connect(opts: RunOptions) -> Any:
    """The Dask client, connected before anything is written (an unreachable scheduler writes nothing)."""
    if opts.executor != "dask":
        return None
    try:
        from distributed import Client
    except ImportError:
        raise RunFolderError("executor = 'dask': not installed; pip install 'mpcbench[dask]'") from None
    try:
        return Client(opts.scheduler, timeout=CONNECT_TIMEOUT_S)
    except Exception as exc:  # distributed raises OSError, TimeoutError, ValueError, TypeError...
        raise RunFolderError(f"scheduler = {opts.scheduler!r}: cannot connect ({type(exc).__name__}: "
                             f"{str(exc)[:120]})") from None


def _check_shared(client: Any, out: Path, shared: str) -> None:
    """Refuse ``--shared-dir`` unless every Dask worker sees the run folder there (finds a file written here)."""
    import secrets

    parts = out / store.PARTS
    parts.mkdir(exist_ok=True)
    token = parts / f".shared-{secrets.token_hex(8)}"
    token.write_text("mpcbench: is this folder shared with the workers?\n")
    try:
        seen = client.run(_sees, str(Path(shared) / store.PARTS / token.name))
    except Exception as exc:  # distributed raises many types for a worker that cannot answer
        seen = {f"{type(exc).__name__}: {str(exc)[:80]}": False}
    finally:
        token.unlink(missing_ok=True)
    blind = sorted(w for w, ok in seen.items() if ok is not True)
    if blind or not seen:
        if not any(parts.iterdir()):
            parts.rmdir()
        raise RunFolderError(f"shared-dir = '{shared}': {len(blind) or 'no'} Dask worker(s) do not see the run "
                             f"folder '{out}' there" + (f" ({blind[0]})" if blind else ""))


def _sees(path: str) -> bool:
    """On a worker: whether ``path`` is there."""
    return Path(path).is_file()


def _write_grid(out: Path, specs: Specs, grid: str, source: str | None) -> None:
    """grid.json and its ids, unless the folder holds them whole, from the same source.

    prepare checked that the folder's grid.json, if any, is this grid's; its ids file is read
    whole and hashed, so that what the end of the run reads there (``grid_set``) is this grid.
    """
    held = _held_grid(out)
    if held is None or held.get("source") != source or grid_set(out, held["grid"]) is None:
        folder.record(out, [out / store.GRID_IDS, out / store.GRID])  # first: a kill leaves nothing unowned
        store.write_ids(out / store.GRID_IDS, ids.id_set(specs.ids))  # unique: prepare saw
        store.write_json(out / store.GRID, {"grid": grid, "episodes": len(specs),
                                            "ids_file": store.GRID_IDS, "source": source})


def run_grid(specs: Specs, todo: Specs, grid: str, out: Path, opts: RunOptions,
             progress: str = "lines", files: dict[str, Any] | None = None, client: Any = None) -> None:
    """Run ``todo`` (a subset of ``specs``) into ``out``, writing each episode as it finishes.

    ``grid``: the grid's identity (``grid_id(specs)``), worked out once by the caller. The
    caller holds the folder's lock. Broken parts of ``todo``'s episodes are named and removed
    before they run again. ``files``: JSON files (name -> content) written first, once
    the folder is known to take the run (``certified.json``).

    ``client``: the Dask client the caller connected before it wrote anything (``connect``),
    closed here; connected here if not given.
    """
    client = client if client is not None else connect(opts)
    try:
        if opts.overwrite:
            folder.clear(out)
        out.mkdir(parents=True, exist_ok=True)
        if client is not None and opts.shared_dir is not None:
            _check_shared(client, out, opts.shared_dir)
        broken = store.tidy(out)  # what a kill left, and the broken batches: never a result
        for why in broken[:5]:
            print(f"mpcbench: warning: {why}: its episodes run again", file=sys.stderr)
        if len(broken) > 5:
            print(f"mpcbench: warning: {len(broken) - 5} more broken batches run again", file=sys.stderr)
        for name, content in (files or {}).items():
            store.write_json(out / name, content)
            folder.record(out, [out / name])
        _write_grid(out, specs, grid, opts.source)
        bar = Progress(len(specs), len(specs) - len(todo), progress)
        parts = store.PartWriter(out)

        def on_result(result: Result) -> None:
            row, steps = result
            parts.add(row, steps)
            bar.finished(row)

        try:
            if client is not None:
                shared = (out, opts.shared_dir) if opts.shared_dir is not None else None
                run_dask(todo, client, opts.episode_timeout, on_result, shared, bar.finished)
            else:
                LocalPool(opts.jobs, opts.episode_timeout).run(
                    todo, on_result, lambda spec: bar.started(f"{spec.label} {spec.solver}"), parts.tick)
        finally:
            parts.close()  # what finished is stored, however the run ends (but a kill -9)
            bar.close()
    finally:
        if client is not None:
            client.close()
