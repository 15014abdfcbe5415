"""What a training's processes share: how seeds are split over them, and how their memory is
measured. The processes themselves are kippo.executors' (`kippo train --workers`, experiments'
`--jobs`); this module imports no other kippo module, so the trainer can use it freely."""

from __future__ import annotations

import numpy as np


def split(items: list, n: int) -> list[list]:
    """Contiguous groups, the first ones one longer when n does not divide len(items); none empty."""
    idx = np.array_split(np.arange(len(items)), min(n, len(items)))
    return [[items[i] for i in g] for g in idx if len(g)]


def memory_mb() -> float:
    """This process's proportional set size (MB): its private pages plus its share of the pages it
    shares (forked workers share most of torch), so summing it over processes counts each page
    once. NaN where /proc has no smaps_rollup."""
    try:
        with open("/proc/self/smaps_rollup") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("Pss:")) / 1024
    except (OSError, StopIteration, ValueError):
        return float("nan")
