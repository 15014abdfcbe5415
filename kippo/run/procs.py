"""What this process may use and uses: its cores, and its memory as a share of pages."""

from __future__ import annotations

import os


def cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def memory_mb() -> float:
    """This process's proportional set size (MB): its private pages plus its share of the pages it
    shares (forked workers share most of torch), so summing it over processes counts each page
    once. NaN where /proc has no smaps_rollup."""
    try:
        with open("/proc/self/smaps_rollup") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("Pss:")) / 1024
    except (OSError, StopIteration, ValueError):
        return float("nan")
