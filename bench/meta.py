"""Run metadata: versions, commit, machine, so a report says where its numbers came from."""

from __future__ import annotations

import datetime as dt
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from solvers import registry

PACKAGES = ("mpcbench", "casadi", "numpy", "scipy", "pandas", "pyarrow", "matplotlib")
EXECUTOR_PACKAGES = ("distributed",)


def version() -> str:
    """The installed mpcbench version."""
    try:
        return metadata.version("mpcbench")
    except metadata.PackageNotFoundError:
        return "unknown"


def package_versions(names: tuple[str, ...] | list[str] = PACKAGES) -> dict[str, str]:
    """Installed versions of ``names`` (``"missing"`` where not installed)."""
    out = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def git_state() -> dict[str, Any]:
    """Commit and dirtiness of the source tree mpcbench runs from, if it is a git checkout."""
    src = Path(__file__).resolve().parent.parent

    def git(*args: str) -> str | None:
        try:
            res = subprocess.run(["git", "-C", str(src), *args], capture_output=True, text=True,
                                 timeout=10, check=False)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return res.stdout.strip() if res.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}


def cpu_model() -> str:
    """The CPU's model name, from /proc/cpuinfo where there is one."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def collect() -> dict[str, Any]:
    """Everything run.json records about the environment."""
    import os

    return {
        "mpcbench_version": version(),
        "git": git_state(),
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": {
            "cpu": cpu_model(),
            "cores": os.cpu_count(),
            "platform": platform.platform(),
            "python": sys.version.split()[0],
        },
        # every package a backend may use (from the registry's records), where installed
        "packages": package_versions() | {k: v for k, v in package_versions(
            [*registry.packages(), *EXECUTOR_PACKAGES]).items() if v != "missing"},
    }
