"""The golden runs: fixed-seed short trainings whose numbers must not change when the code is
reorganised. `python tests/golden/golden.py` (re)writes golden.json; tests/test_golden.py trains
the same runs and compares.

What is compared: every non-timing column of metrics.csv (exactly, as the CSV's text), the
episodes, and a SHA-256 over the final checkpoint's weights and observation statistics. Float
results are bit-exact only for the same library versions on the same CPU instruction set (MKL
and the vectorised kernels round differently with AVX2 and AVX-512), so golden.json holds one
entry per platform (`platforms`: its versions and instruction set, and its runs), each made at a
commit known to be right; the test compares against the entry of the platform it runs on, and
`main()` adds or replaces this platform's entry, keeping the others."""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
GOLDEN = os.path.join(HERE, "golden.json")
TIMING = {"time_s", "sps", "rollout_s", "update_s"}  # columns that measure the machine, not the maths

# name -> (TrainConfig fields); 3 iterations of each
RUNS = {
    "hopper_ppo": dict(env_id="Hopper-v4", algo="ppo", seed=1, total_timesteps=3 * 2048),
    "hopper_kippo": dict(env_id="Hopper-v4", algo="kippo", seed=1, total_timesteps=3 * 2048),
    # the representation's reference arithmetic (--kernels reference): the numbers of hopper_kippo
    # before --kernels fast became the default, unchanged
    "hopper_kippo_reference": dict(env_id="Hopper-v4", algo="kippo", seed=1, total_timesteps=3 * 2048,
                                   kernels="reference"),
    "linear_kippo": dict(env_id="kippo/LinearSystem-v0", algo="kippo", seeds=[1, 2], total_timesteps=3 * 2048),
}


def platform() -> dict:
    """What bit-exactness depends on (kippo.agent.publish.platform, which the zoo's index records too)."""
    from kippo.agent.publish import platform as kippo_platform
    return kippo_platform()


def weights_hash(ckpt: dict) -> str:
    """SHA-256 over the checkpoint's networks and observation statistics, in a fixed key order."""
    h = hashlib.sha256()

    def feed(prefix: str, tree) -> None:
        if isinstance(tree, dict):
            for k in sorted(tree):
                feed(f"{prefix}/{k}", tree[k])
        elif isinstance(tree, torch.Tensor):
            h.update(prefix.encode())
            h.update(tree.detach().cpu().contiguous().numpy().tobytes())
        elif isinstance(tree, np.ndarray):
            h.update(prefix.encode())
            h.update(np.ascontiguousarray(tree).tobytes())
        elif tree is not None:
            h.update(f"{prefix}={tree!r}".encode())

    feed("model", ckpt["model"])
    feed("norm", {k: ckpt[k] for k in ("obs_norm", "reward_norm")})
    return h.hexdigest()


def run(name: str, root: str) -> dict:
    """Train one golden run under root; per seed: metrics (non-timing columns, CSV text), episodes
    (CSV text) and the weights' hash."""
    import pandas as pd

    from kippo import checkpoint as ckpt_mod
    from kippo.config import TrainConfig
    from kippo.training import train

    fields = dict(RUNS[name])
    seeds = fields.get("seeds") or [fields["seed"]]
    if "seeds" in fields:
        fields["run_dir"] = os.path.join(root, name)
    else:
        fields["run_dir"] = os.path.join(root, name, f"s{seeds[0]}")
    cfg = TrainConfig(**fields, track_tensorboard=False, progress=False, workers=1, checkpoint_every=1000)
    results = train(cfg)
    out = {}
    for r in results:
        m = pd.read_csv(os.path.join(r.run_dir, "metrics.csv"))
        m = m[[c for c in m.columns if c not in TIMING]]
        ep = pd.read_csv(os.path.join(r.run_dir, "episodes.csv"))
        ep = ep[[c for c in ep.columns if c not in TIMING]]
        out[str(r.seed)] = {"metrics": m.to_csv(index=False, float_format="%.17g"),
                            "episodes": ep.to_csv(index=False, float_format="%.17g"),
                            "weights_sha256": weights_hash(ckpt_mod.load(r.checkpoint))}
    return out


def main() -> None:
    import warnings
    warnings.simplefilter("ignore", DeprecationWarning)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as root:
        entry = {"platform": platform(), "runs": {name: run(name, root) for name in RUNS}}
    saved = load() if os.path.exists(GOLDEN) else []  # other platforms' entries are kept as they are
    golden = {"platforms": [e for e in saved if e["platform"] != entry["platform"]] + [entry]}
    with open(GOLDEN, "w") as f:
        json.dump(golden, f, indent=1, sort_keys=True)
        f.write("\n")
    print(f"wrote {GOLDEN} ({len(golden['platforms'])} platforms)", file=sys.stderr)


def load() -> list[dict]:
    """golden.json's entries, one per platform (a file of the first layout is one entry)."""
    with open(GOLDEN) as f:
        d = json.load(f)
    return d["platforms"] if "platforms" in d else [d]


if __name__ == "__main__":
    main()
