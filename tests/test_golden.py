"""The golden runs (tests/golden/golden.py): fixed-seed 3-iteration trainings of Hopper-v4 PPO and
KIPPO and of kippo/LinearSystem-v0 KIPPO on seeds 1 and 2, held in two tiers.

- Bit-exact, per platform: every non-timing metrics.csv column, every episode and the final
  weights' hash equal golden.json's entry for this instruction set at the pinned versions
  (pyproject.toml's [tool.uv] constraint-dependencies). It skips, saying why, on an instruction
  set without an entry or in an environment off the pins.
- Portable, on every machine: the same runs' numbers within golden.RTOL of golden.json's
  `portable` reference (measured spread: tests/golden/spread.md). A change to the algorithm fails
  it anywhere; a CPU or a library version alone does not.

A change that must move a number regenerates golden.json (`uv run python tests/golden/golden.py`)
in its own commit, saying why."""

from __future__ import annotations

import importlib.util
import io
import os
import tomllib

import pandas as pd
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
spec = importlib.util.spec_from_file_location("golden", os.path.join(HERE, "golden", "golden.py"))
golden = importlib.util.module_from_spec(spec)
spec.loader.exec_module(golden)
DOC = golden.read()
SAVED = DOC["platforms"]  # the bit-exact entries, one per platform
PORTABLE = DOC.get("portable", {"runs": {}, "made_on": {}})  # tests fail, naming the fix, if absent
ISAS = {"AVX2", "AVX512"}  # the instruction sets of the machines this project runs on


def pins() -> dict[str, str]:
    """pyproject.toml's exact pins of the numeric stack, name -> version."""
    with open(os.path.join(HERE, "..", "pyproject.toml"), "rb") as f:
        deps = tomllib.load(f)["tool"]["uv"]["constraint-dependencies"]
    return dict(d.split("==") for d in deps)


def at_pins(p: dict) -> bool:
    """A platform record's versions are the pinned ones (torch's local build tag aside)."""
    want = pins()
    return all(p[k].split("+")[0] == want[k] for k in ("torch", "numpy", "gymnasium", "mujoco"))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Each golden run trained once for both tiers (and the loss-weight test's variant)."""
    cache: dict = {}

    def get(name: str, **overrides):
        key = (name, tuple(sorted(overrides.items())))
        if key not in cache:
            cache[key] = golden.run(name, str(tmp_path_factory.mktemp(name)), **overrides)
        return cache[key]
    return get


@pytest.mark.slow
@pytest.mark.parametrize("name", list(golden.RUNS))
def test_golden_run_reproduces_bit_for_bit(trained, name):
    here = golden.platform()
    entry = next((e for e in SAVED if e["platform"] == here), None)
    if entry is None:
        # bit-exactness holds per library versions and CPU instruction set only; elsewhere the
        # comparison would test the platform, not the code (the portable tier still runs)
        if not at_pins(here):
            pytest.skip(f"this environment is off pyproject.toml's pins ({here}; pins {pins()}): the bit-exact "
                        "tier holds at the pins only (`uv run` installs them); the portable tier ran")
        gap = next((m["why"] for m in DOC.get("missing", []) if m["cpu_capability"] == here["cpu_capability"]), "")
        pytest.skip(f"golden.json has no bit-exact entry for instruction set {here['cpu_capability']} at the pinned "
                    f"versions{' (' + gap + ')' if gap else ''}: add one with `uv run python tests/golden/golden.py` "
                    "at a commit the portable tier passes; the portable tier ran")
    assert name in entry["runs"], f"golden.json's entry for {here} lacks {name}: regenerate it"
    got = trained(name)
    want = entry["runs"][name]
    assert sorted(got) == sorted(want)
    for seed in want:
        assert got[seed]["metrics"] == want[seed]["metrics"], f"{name} seed {seed}: metrics.csv changed"
        assert got[seed]["episodes"] == want[seed]["episodes"], f"{name} seed {seed}: episodes.csv changed"
        assert got[seed]["weights_sha256"] == want[seed]["weights_sha256"], f"{name} seed {seed}: weights changed"


@pytest.mark.slow
def test_an_avx512_machine_also_reproduces_the_avx2_entry():
    """torch's AVX2 kernels on an AVX-512 CPU (ATEN_CPU_CAPABILITY=avx2) round as an AVX2 CPU does:
    so the bit-exact tier guards both instruction sets' entries on every AVX-512 machine."""
    import subprocess
    import sys
    if golden.platform()["cpu_capability"] != "AVX512":
        pytest.skip("needs an AVX-512 CPU (on this one the test above checks its own entry)")
    if not at_pins(golden.platform()):
        pytest.skip("off pyproject.toml's pins: the bit-exact tier holds at the pins only")
    env = dict(os.environ, ATEN_CPU_CAPABILITY="avx2", PYTHONWARNINGS="ignore")
    r = subprocess.run([sys.executable, os.path.join(HERE, "golden", "golden.py"), "--check"], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "AVX2: all 4 runs bit-exact" in r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("name", list(golden.RUNS))
def test_golden_run_within_the_portable_tolerance(trained, name):
    assert name in PORTABLE["runs"], (f"golden.json has no portable reference for {name}: make it with "
                                      "`uv run python tests/golden/golden.py` at a commit known to be right")
    got = trained(name)
    want = PORTABLE["runs"][name]
    assert sorted(got) == sorted(want)
    for seed in want:
        bad = golden.compare(got[seed]["portable"], want[seed])
        assert not bad, (f"{name} seed {seed}: {len(bad)} of {len(want[seed])} numbers moved by more than "
                         f"golden.RTOL = {golden.RTOL:g} of their scale (a CPU moves them < 1e-4, "
                         "tests/golden/spread.md):\n" + "\n".join(bad[:12]))


@pytest.mark.slow
def test_portable_tier_fails_a_one_percent_change_of_one_loss_weight(trained):
    """The tolerance is narrow enough to see the algorithm: w3 (state prediction) at 0.505 in
    place of 0.5 fails the portable tier on the linear system, on both seeds, by far."""
    from kippo.config import TrainConfig
    assert TrainConfig(env_id="kippo/LinearSystem-v0").w_pred_state == 0.5
    got = trained("linear_kippo", w_pred_state=0.505)
    for seed, want in PORTABLE["runs"]["linear_kippo"].items():
        bad = golden.compare(got[seed]["portable"], want)
        assert len(bad) > 10, (seed, bad)
        weights_off = [line for line in bad if line.startswith("weights/")]
        assert weights_off and any(line.startswith("metrics/pred_state_loss") for line in bad), bad[:12]


def test_compare_passes_what_is_within_the_tolerance_and_names_what_is_not():
    want = {"a": [1.0, 1.0], "b": [0.0, 2.0], "c": [5.0, 10.0], "n": [float("nan"), 1.0]}
    assert golden.compare({"a": [1.0005, 1.0], "b": [-0.0019, 2.0], "c": [5.009, 10.0], "n": [float("nan"), 1.0]},
                          want) == []
    want.pop("n")
    bad = golden.compare({"a": [1.002, 1.0], "b": [float("nan"), 2.0], "d": [0.0, 0.0]}, want)
    assert [line.split(":")[0] for line in bad] == ["b", "c", "d", "a"]  # nan and missing first, then by ratio
    assert "only in golden.json" in bad[1] and "only in the run" in bad[2]


def test_the_recorded_instruction_sets_and_versions_agree_within_the_portable_tolerance():
    """golden.json's bit-exact entries come from machines of both instruction sets and from two
    library versions: their metrics and episodes agree within the portable tolerance (with room:
    the spread is < RTOL / 5), so a CPU alone cannot fail the portable tier on them."""
    def numbers(seed_entry):
        m = pd.read_csv(io.StringIO(seed_entry["metrics"]))
        ep = pd.read_csv(io.StringIO(seed_entry["episodes"]))
        return golden.fingerprint(m, ep, {"model": {}, "obs_norm": None, "reward_norm": None})

    seen = set()
    for a in SAVED:
        for b in SAVED:
            if a is b:
                continue
            for name in a["runs"].keys() & b["runs"].keys():
                for seed in a["runs"][name]:
                    assert golden.compare(numbers(a["runs"][name][seed]), numbers(b["runs"][name][seed]),
                                          rtol=golden.RTOL / 5) == [], (a["platform"], b["platform"], name)
                    seen.add(a["platform"]["cpu_capability"])
    assert seen >= ISAS


def test_the_pins_and_golden_json_name_the_same_versions():
    """Upgrading a pin regenerates what depends on it: the portable reference, a bit-exact entry
    at the pins for each instruction set (or a recorded reason why one is missing), and the zoo's
    eval columns, all made at the pinned versions."""
    import json

    assert at_pins(PORTABLE["made_on"]), (PORTABLE["made_on"], pins())
    have = {e["platform"]["cpu_capability"] for e in SAVED if at_pins(e["platform"])}
    missing = {m["cpu_capability"]: m["why"] for m in DOC.get("missing", [])}
    assert have | set(missing) >= ISAS, f"no bit-exact entry at the pins for {ISAS - have - set(missing)}"
    assert not have & set(missing), f"{have & set(missing)} has an entry and is recorded as missing"
    assert all(len(why) > 20 for why in missing.values())
    with open(os.path.join(HERE, "..", "kippo", "zoo", "index.json")) as f:
        agents = json.load(f)["agents"]
    assert all(at_pins(a["eval"]["platform"]) for a in agents), [a["eval"]["platform"] for a in agents]


def test_uv_run_installs_the_pinned_versions():
    """The suite runs under `uv run`, so the environment is at the pins (on every Python)."""
    p = golden.platform()
    assert at_pins(p), (p, pins())


def test_weights_hash_sees_one_changed_bit():
    import torch
    ckpt = {"model": {"actor_critic": {"w": torch.zeros(3)}, "koopman": None},
            "obs_norm": {"mean": torch.zeros(2)}, "reward_norm": None}
    before = golden.weights_hash(ckpt)
    ckpt["model"]["actor_critic"]["w"][1] = torch.finfo(torch.float32).tiny  # the smallest normal float
    assert golden.weights_hash(ckpt) != before
