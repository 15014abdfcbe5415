"""The benchmarks' measuring children run on this checkout's layout (bench_one imports the
trainer by the paths of several layouts; a move that breaks them must fail here, not at the next
`kippo bench`). Smoke tests: they check that numbers come out, never how large they are."""

import json
import os
import subprocess
import sys

import pytest

from benchmarks import training as bench

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
def test_bench_one_measures_a_batched_training_on_this_layout():
    out = subprocess.run([sys.executable, bench.ONE, "InvertedPendulum-v4", "ppo", "2", "2"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["sps"] > 0 and r["wall_s"] > 0


def test_the_floor_counts_the_representations_products_by_hand():
    """bench_floor's FLOP count on a tiny config, against the products written out by hand."""
    from benchmarks import floor as bench_floor
    from kippo.config import TrainConfig
    cfg = TrainConfig(env_id="Hopper-v4", num_steps=8, num_minibatches=2, hidden_size=4, hidden_layers=1,
                      latent_dim=2, horizon=2).resolve()  # M = 4, La = L = 2
    g = bench_floor.minibatch_gemms(3, 1, cfg)  # obs 3, act 1
    M, H, L = 4, 2, 2
    want = [(M * 3, 3, 4), (4, M * 3, 3), (M * 3, 4, 2), (2, M * 3, 4), (M * 3, 2, 4),  # encoder 3 -> 4 -> 2
            (M * 3, 2, 4), (4, M * 3, 2), (M * 3, 4, 2), (M * 3, 4, 3), (3, M * 3, 4), (M * 3, 3, 4),  # decoder
            (M * 2, 1, 4), (4, M * 2, 1), (M * 2, 4, 2), (2, M * 2, 4), (M * 2, 2, 4),  # action encoder 1 -> 4 -> 2
            (M * H, L, L), (L, M * H, L), (M * H, L, L),  # B
            (M, L, L), (M, L, L), (L, M, L), (M, L, L), (L, M, L), (M, L, L)]  # K over H = 2
    assert sorted(g) == sorted(want)


def test_the_machine_line_names_amds_core():
    """Benchmarks say which core they ran on: AMD's model name is only "AMD EPYC", and its cores
    differ 2x in GEMM rate (the family and model say which)."""
    from benchmarks.report import cpu_name
    amd = "vendor_id\t: AuthenticAMD\ncpu family\t: {}\nmodel\t\t: {}\nmodel name\t: AMD EPYC\n"
    assert cpu_name(amd.format(23, 1)) == "AMD EPYC (family 23 model 1: Zen 1)"
    assert cpu_name(amd.format(23, 49)) == "AMD EPYC (family 23 model 49: Zen 2)"
    assert cpu_name(amd.format(25, 1)) == "AMD EPYC (family 25 model 1: Zen 3)"
    assert cpu_name(amd.format(25, 17)) == "AMD EPYC (family 25 model 17: Zen 4)"
    assert cpu_name(amd.format(99, 1)) == "AMD EPYC (family 99 model 1)"  # unknown: the numbers alone
    intel = "vendor_id\t: GenuineIntel\ncpu family\t: 6\nmodel\t\t: 106\nmodel name\t: Intel(R) Xeon(R) Platinum 8375C\n"
    assert cpu_name(intel) == "Intel(R) Xeon(R) Platinum 8375C"


def test_the_targets_at_the_floor_by_hand():
    """at_floor replaces the representation's measured share by its floor, on numbers chosen so
    the arithmetic is done by hand: PPO's iteration 1 s (0.4 s update); KIPPO on one core 2 s
    (1.4 s update: the representation 1 s), with the spare core 1.5 s (0.9 s update); floor 0.5 s."""
    r = {"ppo_x1": {"sps": 2048, "update_s": 0.4}, "kippo_x1_onecore": {"sps": 1024, "update_s": 1.4},
         "kippo_x1": {"sps": 2048 / 1.5, "update_s": 0.9},
         "ppo_x4": {"sps": 8192, "update_s": 0.5}, "kippo_x4": {"sps": 4096, "update_s": 1.5}}
    got = bench.at_floor({"Hopper-v4": r}, {"Hopper-v4": 0.5}, seeds=4, workers=2)
    assert got["one core"] == pytest.approx((2.0 - 1.0 + 0.5) / 1.0)  # 1.5x
    assert got["spare core"] == pytest.approx((1.5 - 0.9) + (0.4 + 0.5) / 2)  # 1.05x
    # a worker: 2 seeds x 2048 steps in 2 s, its representation share 1 s -> 2 x 0.5 s: still 2 s
    assert got["seeds"] == pytest.approx(4e6 / (8192 / 2.0) / 60)
    assert "halfcheetah" not in got
    got = bench.at_floor({"Hopper-v4": r, "HalfCheetah-v4": r}, {"Hopper-v4": 0.5, "HalfCheetah-v4": 1.0}, 4, 2)
    assert got["halfcheetah"] == pytest.approx(4e6 / (8192 / 3.0) / 60)  # 2 - 1 + 2 x 1.0 = 3 s
