"""The benchmarks' measuring children run on this checkout's layout (bench_one imports the
trainer by the paths of several layouts; a move that breaks them must fail here, not at the next
`kippo bench`). Smoke tests: they check that numbers come out, never how large they are."""

import json
import os
import subprocess
import sys

import pytest

from kippo import bench

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
def test_bench_one_measures_a_batched_training_on_this_layout():
    out = subprocess.run([sys.executable, bench.ONE, "InvertedPendulum-v4", "ppo", "2", "2"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["sps"] > 0 and r["wall_s"] > 0
