"""What a training's processes share: the cores this process may use, how seeds are split over
processes, and each process's memory as a share of pages. The processes themselves are
kippo.run.supervisor's users (`kippo train --workers`, the experiments' `--jobs`)."""

from __future__ import annotations

import os

import numpy as np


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


def split(items: list, n: int) -> list[list]:
    """Contiguous groups, the first ones one longer when n does not divide len(items); none empty."""
    idx = np.array_split(np.arange(len(items)), min(n, len(items)))
    return [[items[i] for i in g] for g in idx if len(g)]
