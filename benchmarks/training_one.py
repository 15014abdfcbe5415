"""One training measurement of `kippo bench`, run as a script in a fresh process on the packages
of this checkout or of another (bench --against puts that checkout first on PYTHONPATH). Every
checkout is measured by this same code, whatever its own bench did; the imports below therefore
accept the layouts of older checkouts too. Prints one JSON line."""

from __future__ import annotations

import json
import os
import resource
import sys
import tempfile
import time
import warnings

if __name__ == "__main__" and sys.path and os.path.abspath(sys.path[0]) == os.path.dirname(os.path.abspath(__file__)):
    sys.path.pop(0)  # run as a file: kippo's modules are not top-level modules

import numpy as np  # noqa: E402

from kippo.config import TrainConfig  # noqa: E402

try:  # this layout (kippo/training/, kippo/run/procs.py)
    from kippo.run.procs import split
    from kippo.training import n_workers, train
except ImportError:  # an older checkout (flat kippo/: kippo.trainer)
    from kippo.trainer import train
    try:
        from kippo.trainer import n_workers
        from kippo.workers import split
    except ImportError:  # older still: no worker processes
        n_workers, split = (lambda cfg: 1), None


def _one(env_id: str, algo: str, seeds: int, iterations: int, **options) -> dict:
    """Runs in a child process: train a few iterations, report steady-state SPS and peak RSS.
    With several seeds the trainer splits them over worker processes: the aggregate SPS is the sum
    of the workers' (each row's sps is its own process's) and the peak RSS this process's plus
    the workers' (each worker counted at the largest worker's peak)."""
    with tempfile.TemporaryDirectory() as d:
        cfg = TrainConfig(env_id=env_id, algo=algo, total_timesteps=2048 * iterations, run_dir=os.path.join(d, "r"),
                          seeds=list(range(1, seeds + 1)) if seeds > 1 else None, progress=False,
                          track_tensorboard=False, checkpoint_every=10**9, **options)
        t = time.perf_counter()
        res = train(cfg)
        wall = time.perf_counter() - t
    workers = n_workers(cfg)
    groups = split(list(range(len(res))), workers) if workers > 1 else [list(range(len(res)))]
    med = lambda i, k: float(np.median([r[k] for r in (res[i].history[1:] or res[i].history)]))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if workers > 1:  # every worker counted at the largest one's peak; shared pages counted in each
        rss += workers * resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return {"sps": sum(med(g[0], "sps") for g in groups), "wall_s": wall, "rollout_s": med(0, "rollout_s"),
            "update_s": med(0, "update_s"), "peak_rss_mb": rss, "pss_mb": getattr(res[0], "memory_mb", float("nan")),
            "workers": workers}


def _value(text: str):
    """A TrainConfig field's value from key=value: an int (workers=1), else the text (spare_core=off)."""
    try:
        return int(text)
    except ValueError:
        return text


if __name__ == "__main__":
    warnings.filterwarnings("ignore")
    env_id, algo, seeds, iterations = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    options = {k: _value(v) for k, v in (a.split("=", 1) for a in sys.argv[5:])}  # TrainConfig fields: spare_core=off
    print(json.dumps(_one(env_id, algo, seeds, iterations, **options)))
