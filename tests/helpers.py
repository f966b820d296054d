"""Backends that misbehave on purpose; registered only by the tests that use them."""

from pathlib import Path

import numpy as np

from mpcbench.solvers import registry


class CrashingBackend:
    """Delegates to ipopt-ms and raises at the third step."""

    def __init__(self, name: str, settings: dict | None = None, warm_start: str = "shifted") -> None:
        self.name = name
        self._inner = registry.create("ipopt-ms")
        self._calls = 0

    def setup(self, problem):
        self._inner.setup(problem)

    def solve(self, state: np.ndarray, goal: np.ndarray):
        if self._calls == 2:
            raise RuntimeError("deliberate crash at step 2")
        self._calls += 1
        return self._inner.solve(state, goal)


class HangingBackend(CrashingBackend):
    """Never returns from its second solve."""

    def solve(self, state, goal):
        if self._calls == 1:
            import time

            time.sleep(3600)
        self._calls += 1
        return self._inner.solve(state, goal)


class SegfaultBackend(CrashingBackend):
    """Kills its own process with SIGSEGV at the second solve, as a native crash would."""

    def solve(self, state, goal):
        if self._calls == 1:
            import faulthandler
            import os
            import signal

            faulthandler.disable()  # pytest's handler would print every thread's stack
            os.kill(os.getpid(), signal.SIGSEGV)
        self._calls += 1
        return self._inner.solve(state, goal)


class WorkerKillingBackend:
    """``null``, except that the first episode it runs kills the process that forked it (a Dask worker), once.

    Once: the file ``$MPCBENCH_TEST_KILL_ONCE`` is created by the first; later episodes find it.
    """

    def __init__(self, name: str, settings: dict | None = None, warm_start: str = "shifted") -> None:
        from mpcbench.solvers.null import NullBackend

        self._inner = NullBackend(name, settings, warm_start)

    def setup(self, problem):
        import os
        import signal
        import time

        try:
            fd = os.open(os.environ["MPCBENCH_TEST_KILL_ONCE"], os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return self._inner.setup(problem)
        os.close(fd)
        os.kill(os.getppid(), signal.SIGKILL)  # the worker; this forked child dies with it
        time.sleep(60)

    def solve(self, state, goal):
        return self._inner.solve(state, goal)


def register_on_workers():
    """A Dask worker plugin that registers ``test-kill-worker`` on every worker, restarted ones too."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class Register(WorkerPlugin):
        name = "mpcbench-test-backends"

        def setup(self, worker):
            registry.register("test-kill-worker", registry.BackendSpec("tests.helpers:WorkerKillingBackend"))

    return Register()


class HostileValuesBackend:
    """``null``, except that its steps report values no table can hold, chosen by its name's last word.

    ``...-iterations``: 2**70 iterations; ``...-bytes``: a native status that is bytes, not UTF-8;
    ``...-extra``: extra figures named like the harness's own columns; ``...-text``: an extra
    figure that is text; ``...-cost``: a cost that is a complex number.
    """

    def __init__(self, name: str, settings: dict | None = None, warm_start: str = "shifted") -> None:
        from mpcbench.solvers.null import NullBackend

        self._inner = NullBackend(name, settings, warm_start)
        self._how = name.rsplit("-", 1)[-1]

    def setup(self, problem):
        self._inner.setup(problem)

    def solve(self, state, goal):
        from dataclasses import replace

        res = self._inner.solve(state, goal)
        return {
            "iterations": lambda: replace(res, iterations=2**70),
            "bytes": lambda: replace(res, native_status=b"\xff\xfe not text"),
            "extra": lambda: replace(res, extra={"step": 0, "solve_time_s": 1e-12, "x": 42}),
            "text": lambda: replace(res, extra={"reported_time_s": "fast"}),
            "cost": lambda: replace(res, cost=1 + 2j),
        }[self._how]()


class FailingSetupBackend(CrashingBackend):
    """Raises as it is set up for a problem."""

    def setup(self, problem):
        raise RuntimeError("deliberate failure in setup")


def poses_grid(tmp_path: Path, count: int, solvers: str = '"rti-osqp"', extra: str = "") -> Path:
    """A grid file of ``count`` seeded random poses on mehrez-free, run by ``solvers`` (TOML list items)."""
    path = tmp_path / "grid.toml"
    path.write_text(f'solvers = [{solvers}]\n{extra}\n[[generator]]\nkind = "random-poses"\nname = "poses"\n'
                    f'count = {count}\nseed = 11\nbase = "mehrez-free"\n')
    return path
