"""How far a CPU or a library version moves the golden runs' numbers: the measurement that the
portable tier's tolerance (golden.RTOL) rests on. Writes tests/golden/spread.md.

    uv run python tests/golden/spread.py            # ~3 min on 2 cores

Two kinds of evidence, each as the worst |a - b| / scale over a group of quantities (golden.
fingerprint's scales: a metric column's largest magnitude, a tensor's norm):

1. golden.json's own bit-exact entries, made on other machines and versions: any two entries
   with the same runs are compared on their metrics and episodes (their weights are stored as a
   hash only). Its AVX2 and AVX-512 entries of torch 2.15 are the two instruction sets; its AVX2
   entries of torch 2.15/mujoco 4.1 and torch 2.16/mujoco 4.2 are two library versions.
2. On this machine, every golden run trained again in a child process with another arithmetic
   path, against the same run with none: torch's scalar kernels instead of its vectorised ones
   (ATEN_CPU_CAPABILITY=default) and MKL's instruction-set-independent path (MKL_CBWR=COMPATIBLE,
   GEMM rounded as on any x86), and on an AVX-512 machine torch's AVX2 kernels
   (ATEN_CPU_CAPABILITY=avx2: this reproduces golden.json's AVX2 entry bit for bit, so it is
   the other instruction set, weights included). These cover the weights, which (1) cannot.
"""

from __future__ import annotations

import importlib.util
import io
import itertools
import json
import os
import subprocess
import sys
import tempfile

import pandas as pd

HERE = os.path.dirname(os.path.abspath(__file__))
_spec = importlib.util.spec_from_file_location("golden", os.path.join(HERE, "golden.py"))
golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(golden)

PATHS = {  # name -> environment of the child process
    "ATEN_CPU_CAPABILITY=default": {"ATEN_CPU_CAPABILITY": "default"},
    "MKL_CBWR=COMPATIBLE": {"MKL_CBWR": "COMPATIBLE"},
}
if golden.platform()["cpu_capability"] == "AVX512":  # the other instruction set, on this machine
    PATHS["ATEN_CPU_CAPABILITY=avx2"] = {"ATEN_CPU_CAPABILITY": "avx2"}


def worst(a: dict, b: dict) -> dict[str, float]:
    """Per group (metrics, episodes, weights): the largest |a - b| / scale over its quantities."""
    out: dict[str, float] = {}
    for k in a.keys() & b.keys():
        group = "weights" if k.startswith(("weights/", "norm/")) else k.split("/")[0]
        (x, scale), y = a[k], b[k][0]
        r = abs(x - y) / scale if scale else (0.0 if x == y else float("inf"))
        out[group] = max(out.get(group, 0.0), r)
    return out


def from_text(seed_entry: dict) -> dict:
    """A bit-exact entry's metrics and episodes (CSV text) as a fingerprint without weights."""
    m = pd.read_csv(io.StringIO(seed_entry["metrics"]))
    ep = pd.read_csv(io.StringIO(seed_entry["episodes"]))
    return golden.fingerprint(m, ep, {"model": {}, "obs_norm": None, "reward_norm": None})


def child(out: str) -> None:
    import torch
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as root:
        runs = {name: {s: r["portable"] for s, r in golden.run(name, root).items()} for name in golden.RUNS}
    with open(out, "w") as f:
        json.dump(runs, f)


def label(p: dict) -> str:
    return f"{p['cpu_capability']} torch {p['torch']} mujoco {p['mujoco']}"


def main() -> None:
    rows = []  # (what, run, group -> worst)
    entries = golden.load()
    for a, b in itertools.combinations(entries, 2):
        for name in sorted(a["runs"].keys() & b["runs"].keys()):
            for seed in a["runs"][name]:
                w = worst(from_text(a["runs"][name][seed]), from_text(b["runs"][name][seed]))
                rows.append((f"golden.json: {label(a['platform'])} vs {label(b['platform'])}", f"{name} s{seed}", w))
    with tempfile.TemporaryDirectory() as tmp:
        got = {}
        for what, extra in [("this machine", {})] + list(PATHS.items()):
            path = os.path.join(tmp, f"{len(got)}.json")
            env = dict(os.environ, PYTHONWARNINGS="ignore", **extra)
            subprocess.run([sys.executable, __file__, "--child", path], env=env, check=True)
            with open(path) as f:
                got[what] = json.load(f)
            print(f"trained the golden runs with {what}", file=sys.stderr)
    base = got.pop("this machine")
    for what, runs in got.items():
        for name in runs:
            for seed in runs[name]:
                rows.append((f"here ({golden.platform()['cpu_capability']}): {what} vs as installed", f"{name} s{seed}",
                             worst(runs[name][seed], base[name][seed])))
    groups = ("metrics", "episodes", "weights")
    lines = ["# The golden runs' spread across CPUs and library versions",
             "",
             "Written by `uv run python tests/golden/spread.py` (its docstring says what each row compares). "
             "Each cell: the largest |a - b| / scale over the group's quantities (golden.fingerprint's scales); "
             "'-' where the row has no such numbers (golden.json stores weights as a hash). "
             f"The portable tier's tolerance is golden.RTOL = {golden.RTOL:g} of the same scales.",
             "",
             f"Platform of this run: `{golden.platform()}`.",
             "",
             "| comparison | run | " + " | ".join(groups) + " |",
             "|---|---|" + "---:|" * len(groups)]
    for what, name, w in rows:
        lines.append(f"| {what} | {name} | " + " | ".join(f"{w[g]:.1e}" if g in w else "-" for g in groups) + " |")
    top = max(v for _, _, w in rows for v in w.values())
    lines += ["", f"Largest over every row: {top:.1e}, {golden.RTOL / top:.0f}x below golden.RTOL." if top else
              "", ""]
    with open(os.path.join(HERE, "spread.md"), "w") as f:
        f.write("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        child(sys.argv[2])
    else:
        main()
