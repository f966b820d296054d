"""What mpcbench owns in an output folder: a manifest of what it wrote, a lock, a completeness seal.

- The manifest (``.mpcbench-manifest.json``) lists every file mpcbench wrote into the folder,
  relative to it. ``--overwrite`` removes exactly those and refuses a folder that holds
  anything else, naming the file; a run into a folder that is neither new, empty nor
  mpcbench's is refused the same way. Folders written before the manifest existed are
  recognised by their fixed names (results.parquet, grid.json, ...).
- The lock (``.mpcbench.lock``, ``flock``) lets one run at a time use a folder; the kernel
  drops it when its process dies, so a killed run never blocks the next.
- The seal (``complete`` in the manifest) is written last, after the tables and the report,
  with the grid id and the sizes of what it covers. ``--resume`` on a grid whose parts are all
  there trusts the tables only when the seal matches them; otherwise it consolidates again.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from mpcbench.bench.record import store

MANIFEST = ".mpcbench-manifest.json"
BUILD = ".build"  # code backends generate (acados), reused across episodes of a problem
LOCK = ".mpcbench.lock"
SEALED = ("results.parquet", "run.json", "report.html", "report.md")
# Names a folder written before the manifest existed holds (mpcbench 0.1.0).
LEGACY = {store.RESULTS, store.STEPS, store.META, store.GRID, "report.md", "report.html",
          # where `make guard` put its comparison
          "compare/compare.md", "compare/compare.html", "compare/figures/compare-speed.png"}
LEGACY_FIGURE = re.compile(r".+-(trajectory|controls)\.png|solve-times\.png|speed-[a-z]+\.png|"
                           r"history-trend\.png|prediction-error\.png|compare-speed\.png")
# a batch of finished episodes, and (older runs) a part of one episode
PART = re.compile(r"b-[0-9a-f]{16}(-[0-9a-f]{8})?\.(results|steps)\.parquet|[0-9a-f]{16}(\.json|\.steps\.parquet)")
TMP = re.compile(r"\..+\.tmp")  # a write mpcbench cut short (every write goes through one)


class FolderError(ValueError):
    """An output folder mpcbench may not write into, or not clear."""


def _read(out: Path) -> dict[str, Any]:
    try:
        data = json.loads((out / MANIFEST).read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) and isinstance(data.get("files"), list) else {}


def manifest(out: Path) -> dict[str, Any]:
    """The folder's manifest (empty when it has none or it is unreadable)."""
    return _read(out)


def _write(out: Path, data: dict[str, Any]) -> None:
    data["files"] = sorted(set(data.get("files", [])) | {MANIFEST})
    store.write_json(out / MANIFEST, data)


def record(out: Path, paths: Iterable[Path]) -> None:
    """Add ``paths`` (each inside ``out``, as written: ``out / name``) to the manifest of files mpcbench wrote."""
    data = _read(out)
    files = set(data.get("files", []))
    if not files and out.is_dir():  # a folder written before the manifest existed: adopt what is ours
        files = {rel for rel in _walk(out) if _ours(out, rel, set(), legacy=True)}
    root = out.resolve()
    for p in paths:
        files.add(Path(p).resolve().relative_to(root).as_posix())
    data["files"] = sorted(files)
    _write(out, data)


def prune(out: Path, keep: Iterable[Path]) -> list[str]:
    """Remove the files the manifest lists but ``keep`` does not (what an earlier write left); returns them.

    Only files mpcbench recorded are touched; the manifest and the lock stay.
    """
    data = _read(out)
    kept = {p.relative_to(out).as_posix() for p in keep} | {MANIFEST, LOCK}
    gone = sorted(set(data.get("files", [])) - kept)
    for rel in gone:
        (out / rel).unlink(missing_ok=True)
    data["files"] = sorted(set(data.get("files", [])) - set(gone))
    _write(out, data)
    return gone


def _ours(out: Path, rel: str, files: set[str], legacy: bool) -> bool:
    parts = rel.split("/")
    if rel in files or rel in (MANIFEST, LOCK) or TMP.fullmatch(parts[-1]) or parts[0] == BUILD:
        return True
    if parts[0] == store.PARTS and len(parts) == 2 and PART.fullmatch(parts[1]):
        return True
    if len(parts) == 1 and store.LEGACY_MORE.fullmatch(rel):  # an older run's steps past steps.parquet's
        return True
    if parts[0] == store.STEPS and len(parts) == 2 and store.STEP_PART.fullmatch(parts[1]):
        return True
    if parts[0] == f"{store.PARTS}" and parts[-1] == store.MERGED and len(parts) == 2:
        return True
    if TMP.fullmatch(parts[0]):  # a staging folder (DuckDB's scratch, steps being written) a kill left
        return True
    if legacy:
        if rel in LEGACY or (len(parts) == 1 and rel.endswith(".parquet") and rel in _legacy_tables(out)):
            return True
        if parts[0] == "figures" and len(parts) == 2 and LEGACY_FIGURE.fullmatch(parts[1]):
            return True
    return False


def _legacy_tables(out: Path) -> set[str]:
    try:
        meta = json.loads((out / store.META).read_text())
        return {f"{t}.parquet" for t in meta.get("tables", [])}
    except (OSError, ValueError, AttributeError, TypeError):
        return set()


def _walk(out: Path) -> Iterator[str]:
    for root, dirs, names in os.walk(out):
        dirs.sort()
        for name in sorted(names):
            yield (Path(root) / name).relative_to(out).as_posix()


def foreign(out: Path) -> list[str]:
    """Files in ``out`` mpcbench did not write (nested mpcbench folders count as its own)."""
    if not out.is_dir():
        return []
    files = set(_read(out).get("files", []))
    legacy = not files and ((out / store.GRID).is_file() or (out / store.RESULTS).is_file())
    # a folder inside with a manifest of its own (``compare --out run/compare``) answers for itself
    nested = {p.parent.relative_to(out).as_posix() for p in out.glob(f"*/**/{MANIFEST}")}
    found = [rel for rel in _walk(out)
             if not any(rel.startswith(n + "/") for n in nested) and not _ours(out, rel, files, legacy)]
    for top in nested:
        found += [f"{top}/{r}" for r in foreign(out / top)]
    return sorted(set(found))


def is_ours(out: Path) -> bool:
    """Whether ``out`` is missing, empty, or holds only what mpcbench wrote."""
    return not out.exists() or (out.is_dir() and not foreign(out))


def check_writable(out: Path, what: str = "out") -> None:
    """Refuse a folder mpcbench may not write into; writes nothing."""
    try:
        if out.exists() and not out.is_dir():
            raise FolderError(f"{what} = '{out}': exists and is not a folder")
        parent = next((p for p in [out, *out.parents] if p.exists()), None)
    except OSError as exc:
        raise FolderError(f"{what} = '{out}': {exc.strerror or exc}") from None
    if parent is None or not parent.is_dir():
        raise FolderError(f"{what} = '{out}': {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise FolderError(f"{what} = '{out}': {parent} is not writable")
    strange = foreign(out)
    if strange:
        more = f" (and {len(strange) - 1} more)" if len(strange) > 1 else ""
        raise FolderError(f"{what} = '{out}': holds '{strange[0]}'{more}, which mpcbench did not write; "
                          "mpcbench writes only into a new, an empty or its own folder")


def clear(out: Path) -> None:
    """Remove what mpcbench wrote into ``out`` (``--overwrite``); refuses if anything else is there."""
    check_writable(out)
    if not out.is_dir():
        return
    for rel in sorted(_walk(out), key=lambda r: (r == MANIFEST, r)):  # the manifest last
        if rel == LOCK:
            continue  # held by this run
        (out / rel).unlink(missing_ok=True)
    for root, dirs, _ in os.walk(out, topdown=False):  # children before their parents
        for d in dirs:
            path = Path(root) / d
            if path.is_dir() and not any(path.iterdir()):
                path.rmdir()


@contextmanager
def made_for(out: Path) -> Iterator[None]:
    """Undo the making of ``out`` (and of its missing parents) if the block raises and leaves them empty.

    A start-up refused after it made the run folder (or its parents) leaves nothing behind.
    """
    absent = [p for p in [out, *out.parents] if not os.path.lexists(p)]  # the deepest first
    try:
        yield
    except BaseException:
        for path in absent:
            try:
                path.rmdir()
            except OSError:  # not empty, or never made: what is left is not ours to remove
                break
        raise


@contextmanager
def lock(out: Path) -> Iterator[None]:
    """Hold the folder's lock for one run; another run on the same folder is refused at once."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            raise FolderError(f"out = '{out}': another mpcbench run (pid {holder}) is using this folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        record(out, [path])
        yield
    finally:
        os.close(fd)  # closing drops the lock


def unseal(out: Path) -> None:
    """Mark the tables as not (yet) matching the parts: consolidation is about to rewrite them."""
    data = _read(out)
    if data.get("complete") is not None:
        data["complete"] = None
        _write(out, data)


def _covered(out: Path) -> list[str]:
    """What the seal covers: the tables, the report and each file of the steps."""
    steps = [p.relative_to(out).as_posix() for p in store.step_files(out)]
    return [*(n for n in SEALED if (out / n).is_file()), *steps]


def seal(out: Path, grid: str) -> None:
    """Record that the tables and the report now hold the whole grid ``grid``."""
    data = _read(out)
    data["complete"] = {"grid": grid, "sizes": {n: (out / n).stat().st_size for n in _covered(out)}}
    _write(out, data)


def sealed(out: Path, grid: str, ids: store.Ids) -> bool:
    """Whether the tables are complete for ``grid``: a matching seal, sizes and episode ids (any order)."""
    seal_ = _read(out).get("complete")
    if not isinstance(seal_, dict) or seal_.get("grid") != grid:
        return False
    sizes = seal_.get("sizes", {})
    try:
        names = _covered(out)
        if not {"results.parquet", "run.json", "report.html"} <= set(names) or set(names) != set(sizes):
            return False
        if any(sizes.get(n) != (out / n).stat().st_size for n in names):
            return False
        return store.holds_exactly(out, ids)
    except Exception:  # any unreadable table means: consolidate again
        return False
