"""Plugins: models and backends of installed distributions, found through entry points.

A distribution declares entry points in the groups ``mpcbench.models`` and ``mpcbench.backends``;
each entry point's name is what users write (``model = "omni"``, ``solvers = ["my-solver"]``)
and its object a ``Model`` / ``BackendSpec`` or a callable returning one. ``load()`` adds them to
``models.MODELS`` and ``registry.REGISTRY`` (which register themselves here as targets) once
per process, when first needed: the CLI calls it at start, and an unknown model or backend
name calls it before it is refused, so a plugin may itself import mpcbench. A plugin that
fails to import, returns something else or takes a name that exists already is left out
and reported by one line in ``ERRORS``; the rest work.
See ``examples/plugin/``.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any

MODEL_GROUP = "mpcbench.models"
BACKEND_GROUP = "mpcbench.backends"
ERRORS: list[str] = []  # one line per broken plugin; the CLI prints them as warnings
FOUND: dict[str, str] = {}  # name -> the entry point that added it
# group -> (the table its entries go into, the type they must have, a function giving an
# entry its name); models.py and registry.py register theirs when imported (no import cycle)
_TARGETS: dict[str, tuple[dict[str, Any], type, Any, Any]] = {}
_LOADED: set[str] = set()


def target(group: str, table: dict[str, Any], kind: type, rename: Any = None,
           reserved: Any = ()) -> None:
    """Where the entries of ``group`` go (called by the module that owns ``table``).

    ``reserved``: further names the entries may not take (the instruments, for backends).
    """
    _TARGETS[group] = (table, kind, rename, reserved)


def _error(name: str, value: str, group: str, exc: BaseException) -> str:
    what = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"plugin {name!r} ({value}, group {group}) is broken and ignored: {type(exc).__name__}" + (
        f": {what}" if what else "")


def load() -> None:
    """Add every installed plugin's entries to the tables registered so far (each group once)."""
    for group in [MODEL_GROUP, BACKEND_GROUP]:
        if group in _LOADED or group not in _TARGETS:
            continue
        _LOADED.add(group)
        table, kind, rename, reserved = _TARGETS[group]
        for ep in entry_points(group=group):
            if ep.name in table or ep.name in reserved:  # refused before its code runs
                ERRORS.append(f"plugin {ep.name!r} ({ep.value}, group {group}) is ignored: the name {ep.name!r} "
                              "is taken")
                continue
            try:
                obj = ep.load()
                item = obj if isinstance(obj, kind) else obj()
                if not isinstance(item, kind):
                    raise TypeError(f"expected an mpcbench {kind.__name__}, got {type(item).__name__}")
                if ep.name in table:
                    raise ValueError(f"the name {ep.name!r} is taken")
                table[ep.name] = rename(item, ep.name) if rename else item
                FOUND[ep.name] = ep.value
            except (Exception, SystemExit) as exc:  # a broken plugin is reported, never fatal (nor an exit)
                ERRORS.append(_error(ep.name, ep.value, group, exc))
