"""The golden runs (tests/golden/golden.py): fixed-seed 3-iteration trainings of Hopper-v4 PPO and
KIPPO and of kippo/LinearSystem-v0 KIPPO on seeds 1 and 2 reproduce golden.json bit for bit:
every non-timing metrics.csv column, every episode and the final weights' hash. A change that
must move a number regenerates golden.json in its own commit, saying why."""

from __future__ import annotations

import importlib.util
import os

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
spec = importlib.util.spec_from_file_location("golden", os.path.join(HERE, "golden", "golden.py"))
golden = importlib.util.module_from_spec(spec)
spec.loader.exec_module(golden)
SAVED = golden.load()  # one entry per platform


@pytest.mark.slow
@pytest.mark.parametrize("name", list(golden.RUNS))
def test_golden_run_reproduces_bit_for_bit(tmp_path, name):
    here = golden.platform()
    entry = next((e for e in SAVED if e["platform"] == here), None)
    if entry is None:
        # bit-exactness holds per library versions and CPU instruction set only; elsewhere the
        # comparison would test the platform, not the code
        pytest.skip(f"golden.json has no entry for this platform {here} (it has "
                    f"{[e['platform'] for e in SAVED]}): add one with `uv run python tests/golden/golden.py` "
                    "run at a commit known to be right")
    if name not in entry["runs"]:  # made on another machine before this run's arithmetic changed
        pytest.skip(f"golden.json's entry for {here} predates {name}'s arithmetic ({entry.get('stale', '')}): "
                    "add it with `uv run python tests/golden/golden.py` on such a machine")
    got = golden.run(name, str(tmp_path))
    want = entry["runs"][name]
    assert sorted(got) == sorted(want)
    for seed in want:
        assert got[seed]["metrics"] == want[seed]["metrics"], f"{name} seed {seed}: metrics.csv changed"
        assert got[seed]["episodes"] == want[seed]["episodes"], f"{name} seed {seed}: episodes.csv changed"
        assert got[seed]["weights_sha256"] == want[seed]["weights_sha256"], f"{name} seed {seed}: weights changed"


def test_weights_hash_sees_one_changed_bit():
    import torch
    ckpt = {"model": {"actor_critic": {"w": torch.zeros(3)}, "koopman": None},
            "obs_norm": {"mean": torch.zeros(2)}, "reward_norm": None}
    before = golden.weights_hash(ckpt)
    ckpt["model"]["actor_critic"]["w"][1] = torch.finfo(torch.float32).tiny  # the smallest normal float
    assert golden.weights_hash(ckpt) != before


def test_golden_json_covers_both_instruction_sets_machines_here_have():
    """The machines here are AVX-512 (Intel) or AVX2 (AMD): an entry for each, or the golden runs
    would skip on one of them."""
    assert {e["platform"]["cpu_capability"] for e in SAVED} >= {"AVX2", "AVX512"}
