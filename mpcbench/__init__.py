"""mpcbench: reproducible solver comparisons for nonlinear MPC of non-holonomic robots.

One import package with three layers, arrows pointing down only:

- ``mpcbench.solvers``: what is compared (the problem, models, integrators, backends);
- ``mpcbench.bench``: how (scenarios, closed-loop episodes, the runner, the store, the CLI);
- ``mpcbench.reports``: what a reader sees (markdown and HTML reports, plots).

The Python API is ``mpcbench.bench.api``; its main entry points are re-exported here and
imported on first use, so ``import mpcbench`` stays cheap.
"""

from __future__ import annotations

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version
from typing import Any

try:
    __version__ = version("mpcbench")
except PackageNotFoundError:  # run from a checkout that is not installed
    __version__ = "0+unknown"

_API = {
    "OcpProblem": "mpcbench.solvers.problem",
    "Obstacle": "mpcbench.solvers.problem",
    "Scenario": "mpcbench.bench.define.scenarios",
    "builtin": "mpcbench.bench.define.scenarios",
    "run_episode": "mpcbench.bench.execute.episode",
    "run": "mpcbench.bench.api",
    "reproduce": "mpcbench.bench.api",
    "report": "mpcbench.bench.api",
    "load": "mpcbench.bench.api",
}
__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    if name in _API:
        return getattr(import_module(_API[name]), name)
    raise AttributeError(f"module 'mpcbench' has no attribute {name!r}")
