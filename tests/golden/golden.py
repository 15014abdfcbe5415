"""The golden runs: fixed-seed short trainings whose numbers must not change when the code is
reorganised. `python tests/golden/golden.py` (re)writes golden.json; tests/test_golden.py trains
the same runs and compares.

What is compared: every non-timing column of metrics.csv (exactly, as the CSV's text), the
episodes, and a SHA-256 over the final checkpoint's weights and observation statistics. Float
results are bit-exact only for the same library versions on the same CPU instruction set (MKL
and the vectorised kernels round differently with AVX2 and AVX-512), so golden.json holds one
entry per platform (`platforms`: its versions and instruction set, and its runs), each made at a
commit known to be right; the test compares against the entry of the platform it runs on, and
`main()` adds or replaces this platform's entry, keeping the others. torch picks its kernels by
the instruction set it reports (`torch.backends.cpu.get_cpu_capability()`), and an AVX-512
machine run with ATEN_CPU_CAPABILITY=avx2 reproduces the entry made on an AVX2 machine bit for
bit (checked: all four runs), so one AVX-512 machine checks both entries (`--check`, which
tests/test_golden.py runs that way). At torch 2.16 the two instruction sets' entries are equal
for these runs; at torch 2.15 they were not (tests/golden/spread.md), so they stay two entries.

The portable tier (`fingerprint`, `compare`, golden.json's `portable`): the same runs' numbers
compared within tolerances, on every machine. Bit-exactness dies with every new CPU or library
release; a tolerance that is wider than what a CPU or a library version moves these numbers, and
far narrower than what a change to the algorithm moves them, keeps guarding the trainer there. The
spread it rests on is measured by tests/golden/spread.py (its output: tests/golden/spread.md)."""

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


# The portable tier's tolerance: a quantity q passes when |got - want| <= RTOL * scale(q).
# Measured (tests/golden/spread.md): AVX2 against AVX-512 (golden.json's torch 2.15 entries),
# torch 2.15/mujoco 4.1 against torch 2.16/mujoco 4.2, torch's scalar kernels
# (ATEN_CPU_CAPABILITY=default) and MKL's compatible path (MKL_CBWR=COMPATIBLE) against the
# vectorised ones move no quantity of these 3-iteration runs by more than 5.2e-5 of its scale
# (episode lengths and counts not at all). RTOL = 1e-3 leaves 19x of room over that spread; a 1 %
# change of one loss weight or of its gradient moves them by far more than 1e-3 (tests/test_golden.py
# trains one to show it fails).
RTOL = 1e-3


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


def fingerprint(metrics, episodes, ckpt: dict) -> dict:
    """What the portable tier compares, as plain floats: every non-timing metrics column per
    iteration (columns that are nan throughout left out), every episode's return and length, and
    per weight tensor three numbers that move with any of its entries (its sum, its L2 norm and
    its projection on a fixed +-1 vector).
    Each quantity comes with the scale its tolerance is relative to: a column's largest magnitude
    over the iterations (a loss that crosses zero is not compared relative to ~0), a tensor's
    L2 norm times sqrt(its size) for the sum and the projection (their size when the entries are
    of random sign)."""
    q: dict[str, tuple[float, float]] = {}  # name -> (value, scale)
    for col in metrics.columns:
        v = metrics[col].to_numpy(dtype=float)
        if np.isnan(v).all():  # a column this algorithm does not log (PPO's representation losses)
            continue
        scale = float(np.max(np.abs(v))) if len(v) else 0.0
        for i, x in enumerate(v):
            q[f"metrics/{col}/{i + 1}"] = (float(x), scale)
    for col in ("episodic_return", "episodic_length"):
        v = episodes[col].to_numpy(dtype=float)
        scale = float(np.max(np.abs(v))) if len(v) else 0.0
        q[f"episodes/{col}/count"] = (float(len(v)), float(len(v)))
        for i, x in enumerate(v):
            q[f"episodes/{col}/{i}"] = (float(x), scale)

    def feed(prefix: str, tree) -> None:
        if isinstance(tree, dict):
            for k in sorted(tree):
                feed(f"{prefix}/{k}", tree[k])
        elif isinstance(tree, (torch.Tensor, np.ndarray)):
            w = (tree.detach().cpu().numpy() if isinstance(tree, torch.Tensor) else tree).astype(np.float64).ravel()
            if w.size == 0:
                return
            signs = np.random.default_rng(w.size).choice([-1.0, 1.0], size=w.size)  # fixed per size
            norm = float(np.linalg.norm(w))
            wide = norm * np.sqrt(w.size)
            q[f"{prefix}/sum"] = (float(w.sum()), wide)
            q[f"{prefix}/l2"] = (norm, norm)
            q[f"{prefix}/proj"] = (float(signs @ w), wide)
        elif isinstance(tree, (int, float)) and not isinstance(tree, bool):
            q[prefix] = (float(tree), abs(float(tree)))

    feed("weights", ckpt["model"])
    feed("norm", {k: ckpt[k] for k in ("obs_norm", "reward_norm")})
    return {k: [v, s] for k, (v, s) in q.items()}


def compare(got: dict, want: dict, rtol: float = RTOL) -> list[str]:
    """The portable tier's verdict: one line per quantity outside its tolerance (or missing on
    either side), worst first; [] when every quantity of `want` is matched by `got`."""
    bad = []
    for k in sorted(set(got) | set(want)):
        if k not in got or k not in want:
            bad.append((float("inf"), f"{k}: only in {'the run' if k in got else 'golden.json'}"))
            continue
        g, (w, scale) = got[k][0], want[k]
        allowed = rtol * scale
        err = abs(g - w)
        if g != g and w != w:  # nan on both sides: the same undefined number
            continue
        if not err <= allowed:  # also catches nan on one side
            bad.append((err / allowed if allowed and err == err else float("inf"),
                        f"{k}: {g!r}, golden {w!r} (|diff| {err:.3g} > {allowed:.3g} = {rtol:g} x scale {scale:.3g})"))
    return [line for _, line in sorted(bad, key=lambda t: -t[0])]


def run(name: str, root: str, **overrides) -> dict:
    """Train one golden run under root; per seed: metrics (non-timing columns, CSV text), episodes
    (CSV text), the weights' hash and the portable tier's fingerprint. `overrides` change
    TrainConfig fields (the tests' deliberate change of a loss weight)."""
    import pandas as pd

    from kippo import checkpoint as ckpt_mod
    from kippo.config import TrainConfig
    from kippo.training import train

    fields = dict(RUNS[name], **overrides)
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
        ckpt = ckpt_mod.load(r.checkpoint)
        out[str(r.seed)] = {"metrics": m.to_csv(index=False, float_format="%.17g"),
                            "episodes": ep.to_csv(index=False, float_format="%.17g"),
                            "weights_sha256": weights_hash(ckpt),
                            "portable": fingerprint(m, ep, ckpt)}
    return out


def main() -> None:
    """(Re)write this platform's bit-exact entry and the portable tier's reference, keeping the
    other platforms' entries and the record of the instruction sets still without one."""
    import subprocess
    import warnings
    warnings.simplefilter("ignore", DeprecationWarning)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as root:
        runs = {name: run(name, root) for name in RUNS}
    here = platform()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True,
                            text=True).stdout.strip()
    entry = {"platform": here, "commit": commit,
             "runs": {n: {s: {k: v for k, v in r.items() if k != "portable"} for s, r in seeds.items()}
                      for n, seeds in runs.items()}}
    portable = {"made_on": here, "commit": commit, "rtol": RTOL,
                "runs": {n: {s: r["portable"] for s, r in seeds.items()} for n, seeds in runs.items()}}
    doc = read() if os.path.exists(GOLDEN) else {}
    golden = dict(doc, platforms=[e for e in load() if e["platform"] != here] + [entry] if doc else [entry],
                  portable=portable)
    with open(GOLDEN, "w") as f:
        json.dump(golden, f, indent=1, sort_keys=True)
        f.write("\n")
    print(f"wrote {GOLDEN} ({len(golden['platforms'])} platforms, the portable reference from this one)",
          file=sys.stderr)


def read() -> dict:
    """golden.json as a whole: `platforms` (the bit-exact entries), `portable` (the portable tier's
    reference), `missing` (instruction sets without an entry at the pinned versions, and why)."""
    with open(GOLDEN) as f:
        d = json.load(f)
    return d if "platforms" in d else {"platforms": [d]}  # a file of the first layout is one entry


def load() -> list[dict]:
    """golden.json's bit-exact entries, one per platform."""
    return read()["platforms"]


def check() -> int:
    """Train the runs and compare them bit for bit with this platform's entry; print what differs.
    0 when all match, 1 when one differs, 2 when there is no entry for this platform."""
    torch.set_num_threads(1)
    here = platform()
    entry = next((e for e in load() if e["platform"] == here), None)
    if entry is None:
        print(f"no bit-exact entry for {here}", file=sys.stderr)
        return 2
    bad = []
    with tempfile.TemporaryDirectory() as root:
        for name, want in entry["runs"].items():
            got = run(name, root)
            for seed in want:
                for k in ("metrics", "episodes", "weights_sha256"):
                    if got[seed][k] != want[seed][k]:
                        bad.append(f"{name} seed {seed}: {k} differs")
    print(f"{here['cpu_capability']}: " + ("; ".join(bad) if bad else f"all {len(entry['runs'])} runs bit-exact"),
          file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["--check"]:
        sys.exit(check())
    main()
