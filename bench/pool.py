"""Isolated execution: every episode in a worker process with a wall-clock limit.

Locally, ``jobs`` persistent worker processes (forked once, so the solvers are already
imported) take one episode at a time; the parent kills a worker whose episode exceeds the
timeout (``timeout`` row) and replaces a worker that dies (``crashed`` row, with the signal).
On Dask, each task forks a child for its episode, so the same timeout holds there, and a
task whose worker is lost is re-run once before it is recorded as ``crashed``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import select
import signal
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

from bench.jobs import EpisodeSpec, Result, failed_row, run_one
from bench.status import Status

OnResult = Callable[[Result], None]


def _signal_name(code: int | None) -> str:
    if code is None:
        return "unknown exit"
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


def _worker(conn: Connection) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    while True:
        spec = conn.recv()
        if spec is None:
            return
        conn.send(run_one(spec))


@dataclass
class _Slot:
    process: Any
    conn: Connection
    spec: EpisodeSpec | None = None
    started: float = 0.0


class LocalPool:
    """``jobs`` worker processes on this machine."""

    def __init__(self, jobs: int, timeout: float) -> None:
        self.jobs, self.timeout = max(1, jobs), timeout
        self._ctx = mp.get_context("fork")

    def _spawn(self) -> _Slot:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_worker, args=(child,), daemon=True)
        proc.start()
        child.close()
        return _Slot(proc, parent)

    def _retire(self, slot: _Slot, kill: bool) -> None:
        if kill and slot.process.is_alive():
            slot.process.kill()
        slot.process.join(timeout=5)
        slot.conn.close()

    def run(self, specs: list[EpisodeSpec], on_result: OnResult) -> None:
        """Run every spec; ``on_result`` gets each result as it finishes (in the parent)."""
        queue = deque(specs)
        slots = [self._spawn() for _ in range(min(self.jobs, len(specs)))]
        try:
            while queue or any(s.spec for s in slots):
                for slot in slots:
                    if slot.spec is None and queue:
                        slot.spec, slot.started = queue.popleft(), time.monotonic()
                        slot.conn.send(slot.spec)
                busy = [s for s in slots if s.spec is not None]
                deadline = min(s.started + self.timeout for s in busy)
                ready = wait([s.conn for s in busy] + [s.process.sentinel for s in busy],
                             timeout=max(0.0, deadline - time.monotonic()))
                for i, slot in enumerate(slots):
                    if slot.spec is None:
                        continue
                    spec = slot.spec
                    if slot.conn in ready:
                        try:
                            result = slot.conn.recv()
                        except (EOFError, OSError):
                            result = None
                        if result is not None:
                            slot.spec = None
                            on_result(result)
                            continue
                    if slot.process.sentinel in ready or not slot.process.is_alive():
                        slot.process.join(timeout=1)
                        why = f"worker {_signal_name(slot.process.exitcode)}"
                        on_result(failed_row(spec, Status.CRASHED, why))
                    elif time.monotonic() - slot.started >= self.timeout:
                        why = f"no result within {self.timeout:g} s; worker killed"
                        on_result(failed_row(spec, Status.TIMEOUT, why))
                    else:
                        continue
                    self._retire(slot, kill=True)
                    slots[i] = self._spawn()
        finally:
            for slot in slots:
                if slot.spec is None and slot.process.is_alive():
                    try:
                        slot.conn.send(None)
                    except OSError:
                        pass
                self._retire(slot, kill=slot.spec is not None)


def run_forked(spec: EpisodeSpec, timeout: float) -> Result:
    """Run one episode in a forked child with a wall-clock limit (for executors without one)."""
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        os.close(read_fd)
        try:
            data = pickle.dumps(run_one(spec))
            with os.fdopen(write_fd, "wb") as f:
                f.write(data)
        finally:
            os._exit(0)
    os.close(write_fd)
    chunks: list[bytes] = []
    end = time.monotonic() + timeout
    with os.fdopen(read_fd, "rb", buffering=0) as f:
        while True:
            left = end - time.monotonic()
            if left <= 0 or not select.select([f], [], [], left)[0]:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                return failed_row(spec, Status.TIMEOUT, f"no result within {timeout:g} s; child killed")
            chunk = f.read(1 << 16)
            if not chunk:
                break
            chunks.append(chunk)
    _, status = os.waitpid(pid, 0)
    if not chunks:
        code = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
        return failed_row(spec, Status.CRASHED, f"child {_signal_name(code)}")
    result: Result = pickle.loads(b"".join(chunks))
    return result


def run_dask(specs: list[EpisodeSpec], scheduler: str, timeout: float, on_result: OnResult) -> None:
    """Run every spec on an existing Dask distributed cluster at ``scheduler``."""
    from distributed import Client, as_completed

    with Client(scheduler) as client:
        futures = {client.submit(run_forked, spec, timeout, key=f"episode-{spec.id}", retries=1, pure=False): spec
                   for spec in specs}
        for fut in as_completed(futures):
            spec = futures[fut]
            try:
                result = fut.result()
            except Exception as exc:  # a worker lost twice: the episode is a result, not the end
                result = failed_row(spec, Status.CRASHED, f"lost worker ({type(exc).__name__}: {exc})")
            on_result(result)
