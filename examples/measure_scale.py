"""Throughput and memory of the harness: `python examples/measure_scale.py [--quick]`.

Measures episodes per second on a 200-episode rti-osqp grid with --jobs 1 and --jobs 2
(parallel efficiency = speed-up / 2), and the peak RSS of the mpcbench process across a
2000-episode grid, sampled every 0.1 s (growth = peak minus the RSS once 10% were done).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

GRID = """solvers = ["rti-osqp"]
[[generator]]
kind = "random-poses"
name = "poses"
count = {count}
seed = 1
base = "mehrez-free"
"""


def _batches(out: Path) -> list[tuple[float, int]]:
    """(time written, episodes) of every batch of finished episodes in ``out/parts``, oldest first."""
    import pyarrow.parquet as pq

    found = []
    for p in (out / "parts").glob("*.results.parquet") if (out / "parts").is_dir() else []:
        try:
            found.append((p.stat().st_mtime, pq.read_metadata(p).num_rows))
        except (OSError, ValueError):  # moved into place while we looked
            continue
    return sorted(found)


def done(out: Path) -> int:
    """Episodes stored so far."""
    return sum(n for _, n in _batches(out))


def steady_rate(out: Path) -> float:
    """Episodes per second between the first and the last batch written (the first batch's episodes excluded)."""
    batches = _batches(out)
    if len(batches) < 2:
        return float("nan")
    return sum(n for _, n in batches[1:]) / (batches[-1][0] - batches[0][0])


def run(count: int, jobs: int, folder: Path, sample: bool = False) -> tuple[float, list[tuple[int, int]]]:
    """Run a ``count``-episode grid with ``jobs``; wall time and (episodes done, RSS) samples."""
    grid = folder / f"grid-{count}.toml"
    grid.write_text(GRID.format(count=count))
    out = folder / f"run-{count}-{jobs}"
    cmd = [sys.executable, "-m", "mpcbench.bench.cli", "run", str(grid), "--out", str(out), "--jobs", str(jobs),
           "--quiet", "--no-history"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd)
    samples: list[tuple[int, int]] = []  # (episodes done, RSS bytes)
    ps = psutil.Process(proc.pid)
    while proc.poll() is None:
        if sample:
            try:
                samples.append((done(out), ps.memory_info().rss))
            except (psutil.Error, OSError):
                pass
        time.sleep(0.1)
    assert proc.returncode == 0, proc.returncode
    return time.perf_counter() - t0, samples


def main() -> None:
    """Print the throughput and memory figures."""
    quick = "--quick" in sys.argv
    n, big = (50, 300) if quick else (200, 2000)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        t1, _ = run(n, 1, folder)
        t2, _ = run(n, 2, folder)
        r1, r2 = steady_rate(folder / f"run-{n}-1"), steady_rate(folder / f"run-{n}-2")
        print(f"{n} episodes, rti-osqp, whole command: --jobs 1 {n / t1:.1f} ep/s ({t1:.1f} s), --jobs 2 "
              f"{n / t2:.1f} ep/s ({t2:.1f} s), efficiency {t1 / t2 / 2:.0%}")
        print(f"{n} episodes, rti-osqp, steady state (first to last episode): --jobs 1 {r1:.1f} ep/s, "
              f"--jobs 2 {r2:.1f} ep/s, parallel efficiency {r2 / r1 / 2:.0%}")
        tb, samples = run(big, 2, folder, sample=True)
        early = next(rss for done, rss in samples if done >= big // 10)
        during = max(rss for done, rss in samples if done < big)  # while episodes run
        peak = max(rss for _, rss in samples)  # including consolidation and the report
        print(f"{big} episodes, --jobs 2: {big / tb:.1f} ep/s; parent RSS at 10% done {early / 2**20:.0f} MB, "
              f"peak while running {during / 2**20:.0f} MB (growth {(during - early) / 2**20:.0f} MB), "
              f"peak with the report {peak / 2**20:.0f} MB (growth {(peak - early) / 2**20:.0f} MB)")


if __name__ == "__main__":
    main()
