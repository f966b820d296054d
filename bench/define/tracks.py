"""References that move: the tracks a scenario may follow instead of stabilizing at a fixed goal.

A track is a pose ``(x, y, theta)`` as a function of time over ``[0, duration]``; after its end
the reference holds the last pose. The heading is the direction of travel, unwrapped (the
robot's heading is a continuous state, not an angle modulo 2 pi). Kinds:

- ``lemniscate``: the figure eight of Gerono, ``x = cx + a sin(w t)``, ``y = cy + a/2 sin(2 w t)``
  with ``w = 2 pi / period``; keys ``center`` [m], ``size`` (a, the half width) [m], ``period``
  [s], ``laps``. It starts at the centre heading pi/4 and ends there, heading the same way.
- ``line``: from ``start`` [m] at ``heading`` [rad] and ``speed`` [m/s] for ``duration`` [s].
- ``lane-change``: along +x from ``start`` at ``speed``, moving ``offset`` [m] sideways between
  ``at`` and ``at + over`` [s] on a quintic (zero lateral speed and acceleration at both ends),
  for ``duration`` [s].
- ``csv``: a file of poses with times, columns ``t, x, y`` and optionally ``theta`` (the
  direction of travel otherwise), times increasing from 0; linear in between. The rows are
  read once, when the scenario is made, and travel with it (a worker needs no file); its
  configuration names the file by its SHA-256.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpcbench.solvers.problem import ProblemError, shown

# each kind's keys and their defaults
KINDS: dict[str, dict[str, Any]] = {
    "lemniscate": {"center": (0.0, 0.0), "size": 1.0, "period": 20.0, "laps": 1},
    "line": {"start": (0.0, 0.0), "heading": 0.0, "speed": 0.5, "duration": 10.0},
    "lane-change": {"start": (0.0, 0.0), "speed": 0.5, "offset": 0.5, "at": 2.0, "over": 4.0, "duration": 12.0},
    "csv": {"csv": ""},
}
MAX_ROWS = 100_000
MAX_BYTES = 16 << 20  # a CSV of MAX_ROWS poses is a few MiB
MAX_DURATION = 1e5  # [s]


@dataclass(frozen=True, slots=True)
class Track:
    """A validated track: its kind, its keys with defaults filled, and (``csv``) its rows."""

    kind: str
    params: tuple[tuple[str, Any], ...]
    rows: tuple[tuple[float, ...], ...] = ()  # csv: (t, x, y, theta) rows
    digest: str = ""  # csv: SHA-256 of the file

    @property
    def duration(self) -> float:
        """How long the track lasts [s]."""
        p = dict(self.params)
        if self.kind == "lemniscate":
            return float(p["period"] * p["laps"])
        if self.kind == "csv":
            return self.rows[-1][0]
        return float(p["duration"])

    def config(self) -> dict[str, Any]:
        """Plain data that determines the reference (the scenario's configuration)."""
        if self.kind == "csv":
            return {"kind": "csv", "sha256": self.digest, "rows": len(self.rows)}
        return {"kind": self.kind, **{k: list(v) if isinstance(v, tuple) else v for k, v in self.params}}

    def describe(self) -> str:
        """One line for the scenario's assumptions."""
        what = ", ".join(f"{k} = {list(v) if isinstance(v, tuple) else v}" for k, v in self.params if k != "csv")
        what = what if self.kind != "csv" else f"{len(self.rows)} poses from {dict(self.params)['csv']}"
        return (f"Follows a {self.kind} track ({what}) for {self.duration:g} s: the stage cost takes each node's "
                "reference pose; the goal is its last pose.")

    def poses(self, t: np.ndarray) -> np.ndarray:
        """(len(t), 3) poses at increasing times ``t`` from 0 (held at the end), heading unwrapped."""
        t = np.minimum(np.asarray(t, dtype=float), self.duration)
        p = dict(self.params)
        if self.kind == "csv":
            knots = np.array(self.rows)
            out = np.stack([np.interp(t, knots[:, 0], knots[:, i]) for i in (1, 2, 3)], axis=1)
            return out
        if self.kind == "lemniscate":
            w, a = 2.0 * math.pi / p["period"], p["size"]
            x = p["center"][0] + a * np.sin(w * t)
            y = p["center"][1] + 0.5 * a * np.sin(2.0 * w * t)
            dx, dy = a * w * np.cos(w * t), a * w * np.cos(2.0 * w * t)
        elif self.kind == "line":
            h = p["heading"]
            x, y = p["start"][0] + p["speed"] * t * math.cos(h), p["start"][1] + p["speed"] * t * math.sin(h)
            dx, dy = np.full_like(t, math.cos(h)), np.full_like(t, math.sin(h))
        else:  # lane-change
            s = np.clip((t - p["at"]) / p["over"], 0.0, 1.0)
            x = p["start"][0] + p["speed"] * t
            y = p["start"][1] + p["offset"] * s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
            inside = (t > p["at"]) & (t < p["at"] + p["over"])
            dx = np.full_like(t, p["speed"])
            dy = np.where(inside, p["offset"] * 30.0 * s * s * (1.0 - s) ** 2 / p["over"], 0.0)
        heading = np.unwrap(np.arctan2(dy, dx)) if len(t) else np.zeros(0)
        return np.stack([x, y, heading], axis=1)


def parse(value: Any, where: Path | None = None) -> Track:
    """A ``track`` table (``{kind = ..., ...}`` or ``{csv = "poses.csv"}``) as a ``Track``.

    ``where``: the folder a relative CSV path is read from (the grid file's; the cwd otherwise).
    Every error is a ``ProblemError`` naming ``track.<key>`` and the value.
    """
    if isinstance(value, Track):
        return value
    if not isinstance(value, dict):
        kinds = " | ".join(k for k in KINDS if k != "csv")
        raise ProblemError("track", value, f"expected a table with kind = {kinds}, or csv = \"poses.csv\"")
    kind = value.get("kind", "csv" if "csv" in value else None)
    if kind not in KINDS:
        raise ProblemError("track.kind", kind, f"expected one of {', '.join(KINDS)}")
    keys = KINDS[kind]
    unknown = sorted(set(value) - set(keys) - {"kind"})
    if unknown:
        raise ProblemError(f"track.{unknown[0]}", value[unknown[0]], f"not a key of a {kind} track; its keys: "
                           f"{', '.join(keys)}")
    if kind == "csv":
        return _read_csv(value.get("csv"), where)
    params = {k: _key(kind, k, value.get(k, default)) for k, default in keys.items()}
    track = Track(kind, tuple(params.items()))
    if not 0 < track.duration <= MAX_DURATION:
        raise ProblemError("track", value, f"lasts {track.duration:g} s: expected more than 0 and at most "
                           f"{MAX_DURATION:g} s")
    return track


def _key(kind: str, key: str, value: Any) -> Any:
    """One key of an analytic track, checked."""
    name = f"track.{key}"
    if key in ("center", "start"):
        if (isinstance(value, str | bytes | dict) or not hasattr(value, "__iter__") or len(list(value)) != 2
                or not all(_finite(v) for v in value)):
            raise ProblemError(name, value, "expected [x, y], two finite numbers [m]")
        return tuple(float(v) for v in value)
    if key == "laps":
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 1000:
            raise ProblemError(name, value, "expected a whole number of laps from 1 to 1000")
        return value
    if not _finite(value):
        raise ProblemError(name, value, "expected a finite number")
    value = float(value)
    if key in ("size", "period", "speed", "over", "duration") and value <= 0:
        raise ProblemError(name, value, "expected a positive number")
    if key == "at" and value < 0:
        raise ProblemError(name, value, "expected a time >= 0 [s]")
    return value


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _read_csv(name: Any, where: Path | None) -> Track:
    """The rows of a CSV track, checked: times increasing from 0, finite poses."""
    if not isinstance(name, str) or not name:
        raise ProblemError("track.csv", name, "expected the path of a CSV file of t, x, y[, theta]")
    path = Path(name) if where is None or Path(name).is_absolute() else where / name
    try:
        if path.exists() and not path.is_file():  # a device (/dev/zero) or a folder: never read
            raise ProblemError("track.csv", name, "not a regular file")
        with path.open("rb") as f:
            data = f.read(MAX_BYTES + 1)
    except OSError as exc:
        raise ProblemError("track.csv", name, f"cannot read ({exc.strerror})") from None
    if len(data) > MAX_BYTES:
        raise ProblemError("track.csv", name, f"larger than {MAX_BYTES >> 20} MiB")
    try:
        reader = csv.DictReader(io.StringIO(data.decode("utf-8")))
        columns = [c.strip() for c in reader.fieldnames or []]
        if not {"t", "x", "y"} <= set(columns):
            raise ProblemError("track.csv", name, f"columns {columns}: expected t, x, y and optionally theta")
        table = [{k.strip(): v for k, v in row.items() if k is not None} for row in reader]
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ProblemError("track.csv", name, f"not a CSV file ({exc})") from None
    if not 2 <= len(table) <= MAX_ROWS:
        raise ProblemError("track.csv", name, f"{len(table)} rows: expected 2 to {MAX_ROWS}")
    try:
        values = np.array([[float(r[c]) for c in ("t", "x", "y")] for r in table])
        theta = np.array([float(r["theta"]) for r in table]) if "theta" in columns else None
    except (TypeError, ValueError):
        raise ProblemError("track.csv", name, "a value of t, x, y or theta is not a number") from None
    t = values[:, 0]
    if not np.all(np.isfinite(values)) or (theta is not None and not np.all(np.isfinite(theta))):
        raise ProblemError("track.csv", name, "a value is not finite")
    if t[0] != 0 or not np.all(np.diff(t) > 0) or t[-1] > MAX_DURATION:
        raise ProblemError("track.csv", name, f"times {shown(t.tolist(), 40)}: expected strictly increasing times "
                           f"from 0 up to {MAX_DURATION:g} s")
    if theta is None:  # the direction of travel
        theta = np.arctan2(np.gradient(values[:, 2], t), np.gradient(values[:, 1], t))
    rows = np.column_stack([values, np.unwrap(theta)])
    return Track("csv", (("csv", name),), tuple(tuple(float(v) for v in r) for r in rows),
                 hashlib.sha256(data).hexdigest())
