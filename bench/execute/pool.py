"""Isolated execution: every episode in a worker process with a wall-clock limit.

Locally, ``jobs`` persistent worker processes (forked once, so the solvers are already
imported) run one episode at a time, each handed the next one ahead; the parent kills a
worker whose episode exceeds the timeout (``timeout`` row) and replaces a worker that dies
(``crashed`` row, with the signal). On Dask, each task forks one child for its batch of
episodes, each episode with its own deadline (a child killed at one, or dead, is replaced for
the rest), so the same timeout holds there; a task whose worker is lost is run again before
it is recorded as ``crashed``.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
import pickle
import select
import signal
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import partial
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from mpcbench.bench.execute.jobs import EpisodeSpec, Result, failed_row, judged, reference_lost, run_stages
from mpcbench.bench.record import store
from mpcbench.bench.record.status import Status
from mpcbench.solvers import registry

OnResult = Callable[[Result], None]
OnStart = Callable[[EpisodeSpec], None]


def _signal_name(code: int | None) -> str:
    if code is None:
        return "unknown exit"
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent(parent: int) -> None:
    """Ask the kernel to SIGKILL this process when its parent dies (Linux), however the parent ends.

    Without it a worker outlives a ``kill -9`` of mpcbench forever: its siblings hold copies of
    the pipes, so it never sees end-of-file.
    """
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the pipe-close watch below still ends idle workers
        pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


def _mute_stdout() -> None:
    """Point this worker's standard output at /dev/null.

    A worker has nothing to say there (results travel through its pipe, warnings go to
    stderr), but solver libraries print from C: acados, for one, prints every QP failure,
    and those lines would land in the middle of the user's progress display.
    """
    sys.stdout.flush()
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)


def _worker(conn: Connection, parent: int) -> None:
    _die_with_parent(parent)
    _mute_stdout()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the parent's handler, inherited by fork
    while True:
        try:
            spec = conn.recv()
        except (EOFError, OSError):
            return
        if spec is None:
            return
        for stage in run_stages(spec):  # each stage is sent as soon as it is done
            conn.send(stage)


@dataclass
class _Slot:
    process: Any
    conn: Connection
    spec: EpisodeSpec | None = None  # the episode its worker runs
    ahead: EpisodeSpec | None = None  # the one handed ahead, which the worker starts as soon as ``spec`` is done
    started: float = 0.0  # when its current stage started
    ran: Result | None = None  # the episode's result while its reference runs (``run_stages``)
    used: bool = False  # has run an episode
    exclusive: bool = False  # ran a backend that needs its own process: retire after it


class LocalPool:
    """``jobs`` worker processes on this machine.

    Each worker holds its episode and the next one (handed ahead, so that it never waits for
    the parent between two); a worker lost with one handed ahead gives it back to the queue.
    """

    def __init__(self, jobs: int, timeout: float) -> None:
        self.jobs, self.timeout = max(1, jobs), timeout
        self._ctx = mp.get_context("fork")
        self._again: list[EpisodeSpec] = []  # handed ahead to a worker that was lost: to run elsewhere
        self._on_start: OnStart | None = None

    def _spawn(self) -> _Slot:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_worker, args=(child, os.getpid()), daemon=True)
        proc.start()
        child.close()
        return _Slot(proc, parent)

    def _retire(self, slot: _Slot, kill: bool) -> None:
        if kill and slot.process.is_alive():
            slot.process.kill()
        slot.process.join(timeout=5)
        slot.conn.close()
        if slot.ahead is not None:
            self._again.append(slot.ahead)
            slot.ahead = None

    def _hand(self, slot: _Slot, spec: EpisodeSpec) -> _Slot:
        """Give ``spec`` to ``slot``'s idle worker; a worker that died while idle is replaced first.

        A backend that needs a process of its own gets a fresh worker, retired after it.
        """
        if own_process(spec.solver) and slot.used:
            self._retire(slot, kill=True)
            slot = self._spawn()
        for _ in range(3):
            try:
                slot.conn.send(spec)
                slot.spec, slot.started, slot.used, slot.ran = spec, time.monotonic(), True, None
                slot.exclusive = own_process(spec.solver)
                return slot
            except OSError:  # BrokenPipeError: it died between episodes
                self._retire(slot, kill=True)
                slot = self._spawn()
        raise RuntimeError("worker processes die as soon as they start")

    def _hand_ahead(self, slot: _Slot, spec: EpisodeSpec) -> bool:
        """Give ``spec`` to ``slot``'s busy worker, to start next (not if either needs a process of its own)."""
        if slot.exclusive or own_process(spec.solver):
            return False
        try:
            slot.conn.send(spec)
        except OSError:  # it is dying: ``_settle`` finds out
            return False
        slot.ahead = spec
        return True

    def run(self, specs: Sequence[EpisodeSpec], on_result: OnResult, on_start: OnStart | None = None,
            on_tick: Callable[[], None] | None = None) -> None:
        """Run every spec; ``on_result`` gets each result as it finishes, ``on_start`` each spec as it starts.

        ``on_tick`` is called at least once a second while episodes run (the runner writes a
        batch that is due even when no episode finishes). ``specs`` is read in order, one spec
        at a time, so a ``Specs`` of a million is never made into a million objects.
        """
        queue = iter(specs)

        def take() -> EpisodeSpec | None:
            return self._again.pop() if self._again else next(queue, None)

        upcoming = take()
        self._on_start = on_start
        slots = [self._spawn() for _ in range(min(self.jobs, len(specs)))]
        try:
            while upcoming is not None or any(s.spec for s in slots):
                for i, slot in enumerate(slots):
                    if slot.spec is None and upcoming is not None:
                        slots[i] = self._hand(slot, upcoming)
                        upcoming = take()
                        self._started(slots[i])
                    if slots[i].spec is not None and slots[i].ahead is None and upcoming is not None \
                            and self._hand_ahead(slots[i], upcoming):
                        upcoming = take()
                busy = [s for s in slots if s.spec is not None]
                deadline = min(s.started + self.timeout for s in busy)
                left = max(0.0, deadline - time.monotonic())
                ready = wait([s.conn for s in busy] + [s.process.sentinel for s in busy],
                             timeout=left if on_tick is None else min(left, 1.0))
                if on_tick is not None:
                    on_tick()
                for i, slot in enumerate(slots):
                    if slot.spec is not None:
                        slots[i] = self._settle(slot, ready, on_result)
                upcoming = upcoming if upcoming is not None else take()
        finally:
            for slot in slots:
                if slot.spec is None and slot.process.is_alive():
                    try:
                        slot.conn.send(None)
                    except OSError:
                        pass
                self._retire(slot, kill=slot.spec is not None)

    def _started(self, slot: _Slot) -> None:
        if slot.spec is not None and self._on_start is not None:
            self._on_start(slot.spec)

    def _settle(self, slot: _Slot, ready: list[Any], on_result: OnResult) -> _Slot:
        """What became of a busy slot's episode: a stage read, a result given, or its worker lost and replaced."""
        spec = slot.spec
        assert spec is not None
        while slot.conn in ready:
            try:
                result = slot.conn.recv()
            except (EOFError, OSError):
                result = None
            ran = slot.ran
            if result is not None and ran is None:  # the episode: now its reference
                slot.ran, slot.started = result, time.monotonic()
                if _has_data(slot.conn):  # its outcome is there already (none to run): no second wait
                    continue
                return slot
            if result is not None and ran is not None:
                slot.spec, slot.ahead, slot.ran, slot.started = slot.ahead, None, None, time.monotonic()
                on_result(judged(ran, result))
                self._started(slot)
                if slot.exclusive:
                    self._retire(slot, kill=True)
                    return self._spawn()
                return slot
            break
        if slot.process.sentinel in ready or not slot.process.is_alive():
            slot.process.join(timeout=1)
            status, why = Status.CRASHED, f"worker {_signal_name(slot.process.exitcode)}"
        elif time.monotonic() - slot.started >= self.timeout:
            status, why = Status.TIMEOUT, f"no result within {self.timeout:g} s; worker killed"
        else:
            return slot
        if slot.ran is None:
            on_result(failed_row(spec, status, why))
        else:  # the episode is done: its reference is what was lost
            on_result(judged(slot.ran, reference_lost(status, why)))
        self._retire(slot, kill=True)
        return self._spawn()


def _has_data(conn: Connection) -> bool:
    """Whether ``conn`` has a message to read now (a closed pipe counts: reading it says so)."""
    try:
        return conn.poll()
    except (EOFError, OSError):
        return True


class ChildFailed(RuntimeError):
    """A forked child that gave no result: killed at its deadline, or dead."""

    def __init__(self, status: Status, why: str, done: list[Any] | None = None) -> None:
        super().__init__(why)
        self.status = status
        self.done = done or []  # the stages the call had finished (``_children``)


def _read(f: Any, n: int, deadline: float) -> bytes | None:
    """Exactly ``n`` bytes from pipe ``f`` by ``deadline`` (``TimeoutError`` past it), or ``None`` at its end."""
    buf = bytearray()
    while len(buf) < n:
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([f], [], [], left)[0]:
            raise TimeoutError
        chunk = f.read(min(n - len(buf), 1 << 20))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


def _children(calls: list[Callable[[], Iterable[Any]]], timeout: float) -> Iterator[list[Any] | ChildFailed]:
    """The stages of each of ``calls``, in order, made in forked children, each stage within ``timeout`` seconds.

    A call yields its stages (``run_stages``: the episode, then its reference); each gets its
    own deadline. One child makes the calls one after the other and sends each stage back
    (pickled) once it has it, so a batch pays for one fork, not one per call. A call past a
    stage's limit (its child is killed) or whose child dies gives a ``ChildFailed`` in its
    place, holding the stages it had finished, and a new child takes the calls after it.
    """
    i = 0
    while i < len(calls):
        read_fd, write_fd = os.pipe()
        parent = os.getpid()
        pid = os.fork()
        if pid == 0:  # child
            os.close(read_fd)
            _serve(calls[i:], write_fd, parent)
        os.close(write_fd)
        alive = True
        try:
            with os.fdopen(read_fd, "rb", buffering=0) as f:
                while i < len(calls):
                    done, failed = _stages(f, pid, timeout)
                    i += 1
                    if failed is not None:
                        alive = False
                        yield failed
                        break
                    yield done
        finally:
            if alive:  # done (it exits), or the caller stopped asking (it is killed)
                if i < len(calls):
                    os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)


def _serve(calls: list[Callable[[], Iterable[Any]]], write_fd: int, parent: int) -> None:
    """In the forked child: make each call's stages and send each, framed, as it comes; then exit."""
    _die_with_parent(parent)
    _mute_stdout()
    try:
        with os.fdopen(write_fd, "wb") as f:
            for call in calls:
                for stage in itertools.chain(((True, x) for x in call()), [(False, None)]):
                    blob = pickle.dumps(stage)
                    f.write(len(blob).to_bytes(8, "little") + blob)
                    f.flush()
    finally:
        os._exit(0)


def _stages(f: Any, pid: int, timeout: float) -> tuple[list[Any], ChildFailed | None]:
    """One call's stages read from its child ``pid``, each within ``timeout``; and how the child failed, if it did.

    A child that fails is reaped here (killed first when it is past the limit).
    """
    done: list[Any] = []
    while True:
        deadline = time.monotonic() + timeout
        try:
            head = _read(f, 8, deadline)
            data = _read(f, int.from_bytes(head, "little"), deadline) if head is not None else None
        except TimeoutError:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return done, ChildFailed(Status.TIMEOUT, f"no result within {timeout:g} s; child killed", done)
        if data is None:  # the child died before this call's next stage
            _, status = os.waitpid(pid, 0)
            code = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
            return done, ChildFailed(Status.CRASHED, f"child {_signal_name(code)}", done)
        more, stage = pickle.loads(data)
        if not more:
            return done, None
        done.append(stage)


def in_child(fn: Callable[..., Any], *args: Any, timeout: float = 3600.0) -> Any:
    """``fn(*args)`` in a forked child with a wall-clock limit; its result comes back pickled.

    For work that must not share a process with other backends (``own_process`` quirk: two
    copies of one native library) and for executors without a timeout of their own. Raises
    ``ChildFailed`` when the child is killed at its deadline or dies.
    """
    [out] = _children([lambda: [fn(*args)]], timeout)
    if isinstance(out, ChildFailed):
        raise out
    return out[0]


def forked_results(specs: list[EpisodeSpec], timeout: float) -> Iterator[Result]:
    """Each episode's result, in order, run in forked children with a wall-clock limit each (``_children``).

    For executors without a timeout of their own. An ``own_process`` backend's episode gets a
    child of its own; the others share one as long as none fails.
    """
    runs: list[list[EpisodeSpec]] = [[]]
    for spec in specs:
        if own_process(spec.solver):
            runs += [[spec], []]
        else:
            runs[-1].append(spec)
    for run in runs:
        for spec, out in zip(run, _children([partial(run_stages, s) for s in run], timeout), strict=True):
            if not isinstance(out, ChildFailed):
                yield judged(*out)
            elif out.done:  # the episode is done: its reference is what was lost
                yield judged(out.done[0], reference_lost(out.status, str(out)))
            else:
                yield failed_row(spec, out.status, str(out))


def run_forked(spec: EpisodeSpec, timeout: float) -> Result:
    """Run one episode in a forked child with a wall-clock limit."""
    return next(forked_results([spec], timeout))


def own_process(solver: str) -> bool:
    """Whether ``solver`` must run in a process that has run no other backend."""
    spec = registry.REGISTRY.get(solver)
    return spec is not None and "own_process" in spec.quirks


DASK_BATCH = 16  # episodes per Dask task (fewer, so that the scheduler's cost per task is shared)
# with --shared-dir a lost worker costs only what it had not stored, so a task may hold more,
# and the workers write fewer, larger batches
DASK_SHARED_BATCH = 64


def run_batch(specs: list[EpisodeSpec], timeout: float, shared: str | None = None, tag: str = "") -> list[Result]:
    """Run ``specs`` one after the other, each in a forked child with its own wall-clock limit.

    ``shared``: the run folder as this worker sees it. The episodes are then stored there as
    they finish (batches named with ``tag``, the task's), and only their summaries come back.
    Run again after its worker was lost, the task skips the episodes its first run stored.
    """
    if shared is None:
        return list(forked_results(specs, timeout))
    out = Path(shared)
    if not (out / store.PARTS).is_dir():
        raise FileNotFoundError(f"shared-dir = '{shared}': no {store.PARTS}/ there on this worker")
    stored = store.tagged_rows(out, tag)
    writer = store.PartWriter(out, tag=tag)
    try:
        for row, steps in forked_results([s for s in specs if s.id not in stored], timeout):
            writer.add(row, steps)  # written when due (episodes or seconds since the last write)
            stored[row["episode_id"]] = row
    finally:
        writer.close()
    return [(stored[s.id], []) for s in specs]


DASK_AHEAD = 8  # tasks per worker submitted ahead of the results: the client holds these, not the grid


def dask_batches(specs: Sequence[EpisodeSpec], workers: int,
                 size: int = DASK_BATCH) -> Iterator[list[EpisodeSpec]]:
    """``specs`` in tasks of at most ``size`` episodes, and four tasks per worker or more when there are enough.

    Made one task at a time, as they are submitted.
    """
    size = max(1, min(size, len(specs) // max(1, 4 * workers)))
    for i in range(0, len(specs), size):
        yield list(specs[i:i + size])


def task_tag(batch: list[EpisodeSpec]) -> str:
    """The tag of a Dask task's batches in a shared run folder (from its first episode's id)."""
    import hashlib

    return hashlib.sha256(batch[0].id.encode()).hexdigest()[:8]


def run_dask(specs: Sequence[EpisodeSpec], client: Any, timeout: float, on_result: OnResult,
             shared: tuple[Path, str] | None = None, on_stored: Callable[[dict[str, Any]], None] | None = None,
             size: int | None = None) -> None:
    """Run every spec on the Dask distributed cluster ``client`` is connected to, a batch per task.

    Results come back to the client, which stores them like the local pool's. A task whose
    worker is lost is run again (its whole batch, at most ``size`` episodes: ``DASK_BATCH``
    by default, ``DASK_SHARED_BATCH`` with ``shared``); lost for good, its episodes are
    recorded as ``crashed``.

    ``shared``: (the run folder here, the same folder as the workers see it). The workers
    store the episodes there as they finish, and only the summaries come back
    (``on_stored``); a task run again after a lost worker runs only the episodes its first
    run had not stored, and a task lost for good is recorded ``crashed`` for those alone.

    At most ``DASK_AHEAD`` tasks per worker are submitted ahead of their results, and one more
    as each finishes, so that the client's memory does not grow with the grid.
    """
    from distributed import as_completed

    workers = max(1, len(client.scheduler_info().get("workers", {})))
    futures: dict[Any, tuple[list[EpisodeSpec], str]] = {}
    size = size or (DASK_SHARED_BATCH if shared is not None else DASK_BATCH)
    tasks = dask_batches(specs, workers, size)
    running = as_completed()

    def submit(batch: list[EpisodeSpec]) -> None:
        tag = task_tag(batch)
        fut = client.submit(run_batch, batch, timeout, str(shared[1]) if shared else None, tag,
                            key=f"episodes-{batch[0].id}-{len(batch)}", retries=1, pure=False)
        futures[fut] = (batch, tag)
        running.add(fut)

    for batch in itertools.islice(tasks, DASK_AHEAD * workers):
        submit(batch)
    for fut in running:
        batch, tag = futures.pop(fut)
        following = next(tasks, None)
        if following is not None:  # before this one's results are stored, so that the workers keep busy
            submit(following)
        try:
            results, lost = fut.result(), []
        except Exception as exc:  # a worker lost for good: the episodes are results, not the end
            why = f"lost worker ({type(exc).__name__}: {exc})"
            stored = store.tagged_rows(shared[0], tag) if shared is not None else {}
            results = [(stored[s.id], []) for s in batch if s.id in stored]
            lost = [failed_row(s, Status.CRASHED, why) for s in batch if s.id not in stored]
        if shared is None:
            for result in results:
                on_result(result)
        elif on_stored is not None:
            for row, _ in results:
                on_stored(row)
        for result in lost:
            on_result(result)
        fut.release()  # the client keeps no result it has stored
