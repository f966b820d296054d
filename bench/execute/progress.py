"""Progress of a grid, as a terminal wants it and as a log file wants it.

- ``bar``: on a terminal, a bar that names the episode running now;
- ``episodes``: one plain line per finished episode (``-v``);
- ``lines``: plain lines every 10 % of the grid or every 30 s, whichever comes first (the
  default when stderr is not a terminal: logs get no carriage returns);
- ``none``: nothing (``--quiet``).
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

MODES = ("bar", "episodes", "lines", "none")
EVERY_S = 30.0
EVERY_FRACTION = 0.1


def choose(quiet: bool, verbose: bool, stream: TextIO | None = None) -> str:
    """The mode for these flags and this stream (standard error by default)."""
    stream = stream or sys.stderr
    if quiet:
        return "none"
    if verbose:
        return "episodes"
    return "bar" if stream.isatty() else "lines"


class Progress:
    """Reports the episodes of one grid as they start and finish."""

    def __init__(self, total: int, done: int, mode: str = "lines", stream: TextIO | None = None) -> None:
        if mode not in MODES:
            raise ValueError(f"progress = {mode!r}: expected one of {', '.join(MODES)}")
        self.total, self.done, self.mode, self.stream = total, done, mode, stream or sys.stderr
        self.failures = 0
        self._t0 = self._last = time.monotonic()
        self._next = done + max(1, round(EVERY_FRACTION * total))
        self._bar: Any = None
        if mode == "bar":
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=done, unit="ep", dynamic_ncols=True, file=self.stream)

    def started(self, label: str) -> None:
        """An episode was handed to a worker."""
        if self._bar is not None:
            self._bar.set_description_str(label[:40], refresh=True)

    def finished(self, row: dict[str, Any]) -> None:
        """An episode's result was stored."""
        self.done += 1
        self.failures += bool(row.get("failed"))
        if self._bar is not None:
            self._bar.set_postfix_str(f"failures {self.failures}", refresh=False)
            self._bar.update(1)
            return
        now = time.monotonic()
        if self.mode == "episodes" or (self.mode == "lines" and (
                self.done >= self._next or now - self._last >= EVERY_S or self.done == self.total)):
            label = f"{row.get('scenario', '?')}" + (f"[{row['variant']}]" if row.get("variant") else "")
            what = f" {label} {row.get('solver', '?')} {row.get('status', '?')}" if self.mode == "episodes" else ""
            print(f"[{self.done:>{len(str(self.total))}}/{self.total}] {100 * self.done / self.total:3.0f}%"
                  f"{what} (failures {self.failures}, {now - self._t0:.1f} s)", file=self.stream, flush=True)
            self._last = now
            while self._next <= self.done:
                self._next += max(1, round(EVERY_FRACTION * self.total))

    def close(self) -> None:
        """The grid ended (or was interrupted)."""
        if self._bar is not None:
            self._bar.close()
