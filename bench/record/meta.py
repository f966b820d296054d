"""Run metadata: versions, commit, machine, so a report says where its numbers came from."""

from __future__ import annotations

import datetime as dt
import functools
import json
import platform
import re
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path
from typing import Any

from mpcbench.solvers import registry

PACKAGES = ("mpcbench", "casadi", "numpy", "scipy", "pandas", "pyarrow", "matplotlib")
EXECUTOR_PACKAGES = ("distributed",)


@functools.cache
def version() -> str:
    """The installed mpcbench version (read once per process: every episode id asks for it)."""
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


def _own_checkout() -> Path | None:
    """The source checkout mpcbench runs from, if it is one of mpcbench's own (its pyproject names it)."""
    root = Path(__file__).resolve().parents[2]  # bench/record/ -> the repository (symlinks resolved)
    try:
        project = tomllib.loads((root / "pyproject.toml").read_text()).get("project", {})
    except (OSError, ValueError):
        return None
    return root if isinstance(project, dict) and project.get("name") == "mpcbench" else None


def install_info() -> str:
    """How mpcbench was installed: ``editable <url>``, ``wheel <url>``, ``index`` or ``not installed``."""
    dists = list(metadata.distributions(name="mpcbench"))  # a checkout's egg-info may come first
    if not dists:
        return "not installed"
    direct = None
    for dist in dists:
        try:
            direct = json.loads(dist.read_text("direct_url.json") or "null")  # PEP 610
        except ValueError:
            continue
        if direct is not None:
            break
    if not isinstance(direct, dict):
        return "index"
    kind = "editable" if direct.get("dir_info", {}).get("editable") else (
        "archive" if "archive_info" in direct else "directory")
    return f"{kind} {direct.get('url', '')}".strip()


def git_state() -> dict[str, Any]:
    """Commit and dirtiness of the checkout mpcbench runs from, only if it is mpcbench's own repository.

    An installed copy (a wheel in a venv that sits in someone else's repository, say) records
    its version and how it was installed instead of a commit that is not its own.
    """
    src = _own_checkout()
    if src is None:
        return {"commit": None, "dirty": None, "install": install_info()}

    def git(*args: str) -> str | None:
        try:
            res = subprocess.run(["git", "-C", str(src), *args], capture_output=True, text=True,
                                 timeout=10, check=False)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return res.stdout.strip() if res.returncode == 0 else None

    top = git("rev-parse", "--show-toplevel")
    commit = git("rev-parse", "HEAD") if top and Path(top).resolve() == src else None
    if commit is None:
        return {"commit": None, "dirty": None, "install": install_info()}
    return {"commit": commit, "dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
            "install": install_info()}


MACHINE_ENV = "MPCBENCH_MACHINE"  # a name for this machine: its runs form series of their own in the history
MACHINE_NAME_MAX = 100


def check_machine_name(name: str) -> str:
    """A machine name as given (``--machine``, $MPCBENCH_MACHINE), or a one-line ``ValueError``."""
    if not name.strip() or len(name) > MACHINE_NAME_MAX or not name.isprintable():
        raise ValueError(f"machine = {name[:MACHINE_NAME_MAX]!r}: expected a printable name of 1 to "
                         f"{MACHINE_NAME_MAX} characters")
    return name.strip()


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
        } | ({"name": os.environ[MACHINE_ENV]} if os.environ.get(MACHINE_ENV) else {}),
        # every package a backend may use (from the registry's records), where installed
        "packages": package_versions() | {k: v for k, v in package_versions(
            [*registry.packages(), *EXECUTOR_PACKAGES]).items() if v != "missing"},
    }


def conditions() -> dict[str, Any]:
    """What else the machine was doing as a run began: load average, CPU frequency governor, busy processes.

    ``doubts`` names what would make its timings doubtful. Where a figure cannot be read
    (another operating system, a container without /sys), it is ``-1`` or ``"unknown"``.
    """
    import os

    load = os.getloadavg() if hasattr(os, "getloadavg") else (-1.0, -1.0, -1.0)
    try:
        governor = Path("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor").read_text().strip()
    except OSError:
        governor = "unknown"
    cond: dict[str, Any] = {"load_1min": round(load[0], 2), "load_5min": round(load[1], 2),
                            "governor": governor or "unknown", "busy_processes": _busy_processes()}
    return cond | {"doubts": doubts(cond, os.cpu_count() or 1)}


def _busy_processes() -> int:
    """User processes other than this one that are running or runnable now (-1: not known here)."""
    import os

    try:
        pids = [int(p) for p in os.listdir("/proc") if p.isdigit() and int(p) != os.getpid()]
    except OSError:
        return -1
    busy = 0
    for pid in pids:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            user = bool(Path(f"/proc/{pid}/cmdline").read_bytes())  # kernel threads have no command line
        except OSError:
            continue  # ended meanwhile
        busy += user and stat.rsplit(")", 1)[-1].split()[:1] == ["R"]
    return busy


def doubts(cond: dict[str, Any], cores: int) -> list[str]:
    """Why a run's timings may not be clean, one phrase each (empty: nothing against them)."""
    out = []
    # the load average lags (a minute's mean): only a saturated machine counts, the busy processes are now
    if cond.get("load_1min", -1) >= cores:
        out.append(f"load average {cond['load_1min']:g} on {cores} cores")
    if cond.get("busy_processes", -1) > 0:
        out.append(f"{cond['busy_processes']} other busy process(es)")
    if cond.get("governor") not in ("performance", "unknown", None):
        out.append(f"CPU frequency governor {cond['governor']} (not performance)")
    return out


class RunError(ValueError):
    """A folder that does not hold a readable mpcbench run."""


# run.json fields the reports read, and what each must be (a field a report reads is never taken on trust)
_RUN_FIELDS: dict[str, tuple[type | tuple[type, ...], str]] = {
    "episodes": (int, "a count of episodes"), "wall_time_s": ((int, float), "seconds"), "kind": (str, "text"),
    "command": (str, "text"), "solvers": (list, "a list of backend names"), "executor": (str, "text"),
    "jobs": (int, "a count of workers"), "scenarios": (dict, "a table of scenarios"),
    "backends": (dict, "a table of backends"), "machine": (dict, "a table"), "packages": (dict, "a table"),
}


def _meta_problem(meta: dict[str, Any]) -> str:
    """What is wrong with ``meta``'s fields (the first), or empty."""
    for key, (kind, what) in _RUN_FIELDS.items():
        value = meta.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, kind)
                                  or (isinstance(value, int) and value < 0)):
            return f"{key} = {json.dumps(value)[:60]}: expected {what}"
    for name in meta.get("tables", []):
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", name):
            return f"tables: {json.dumps(name)[:60]} is not a table name"
    return ""


def read_run_meta(path: Path) -> dict[str, Any]:
    """A run folder's run.json, its fields checked (``RunError`` names the first that is wrong)."""
    if not (path / "run.json").is_file() or not (path / "results.parquet").is_file():
        raise RunError(f"run = '{path}': not an mpcbench run (no run.json and results.parquet)")
    try:
        meta = json.loads((path / "run.json").read_text())
    except (OSError, ValueError) as exc:
        raise RunError(f"run = '{path}': run.json unreadable ({type(exc).__name__})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("tables", []), list):
        raise RunError(f"run = '{path}': run.json is not an mpcbench run's metadata")
    why = _meta_problem(meta)
    if why:
        raise RunError(f"run = '{path}': run.json: {why}")
    return meta
