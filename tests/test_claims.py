"""kippo.experiments.claims: the thesis' Section 4.3 claims as statistics with intervals, on
standardised trials whose truth is built in (the claim holds, its opposite holds, noise only),
and their statistics by hand on a tiny table."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from kippo.experiments import claims

PARAMS = ["w_rec", "w_pred_latent", "w_pred_state", "latent_dim", "horizon", "hidden_layers", "hidden_size"]
BY_KEY = {c.key: c for c in claims.CLAIMS}


def trials(n: int, z_mean, z_std=lambda p: 1.0, noise: float = 0.3, seed: int = 0) -> pd.DataFrame:
    """n trials of Table 4.8's space (drawn uniformly) whose Mean is z_mean(params) plus noise."""
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n):
        p = {"w_rec": round(float(rng.integers(0, 21)) * 0.05, 2), "w_pred_latent": round(float(rng.integers(0, 21)) * 0.05, 2),
             "w_pred_state": round(float(rng.integers(0, 21)) * 0.05, 2),
             "latent_dim": int(rng.choice([16, 32, 48, 64])), "horizon": int(rng.choice([1, 3, 5, 10])),
             "hidden_layers": int(rng.choice([1, 2, 3])), "hidden_size": int(rng.choice([64, 128, 192, 256]))}
        rows.append({**p, "z_mean": z_mean(p) + noise * rng.normal(), "z_std": z_std(p)})
    return pd.DataFrame(rows)


def run(key: str, df: pd.DataFrame, reps: int = 1000) -> dict:
    return claims.check(BY_KEY[key], claims.columns(df, PARAMS), reps=reps)


def test_statistics_by_hand_on_six_trials():
    df = pd.DataFrame({"latent_dim": [16, 16, 32, 32, 48, 48], "z_mean": [-1.0, -0.5, 0.2, 0.4, 1.0, 0.6],
                       "z_std": [2.0, 1.0, 1.0, 1.0, 0.5, 0.7],
                       **{p: [1] * 6 for p in PARAMS if p != "latent_dim"}})
    c = claims.columns(df, PARAMS)
    # the worst median Mean among latent >= 32: min(median(0.2, 0.4), median(1.0, 0.6)) = 0.3
    assert BY_KEY["latent_32_beats"].statistic(c) == pytest.approx(0.3)
    # latent 16 minus latent >= 32: -0.75 - median(0.2, 0.4, 1.0, 0.6) = -0.75 - 0.5
    assert BY_KEY["latent_16_worse"].statistic(c) == pytest.approx(-1.25)
    assert BY_KEY["latent_48_std"].statistic(c) == pytest.approx(0.6)
    # the range of the group medians: 0.8 - (-0.75)
    assert claims.median_range("latent_dim")(c) == pytest.approx(1.55)
    # IQR at 32 is 0.1, the smallest other is 0.2 (48) -> -0.1
    assert claims.iqr_gap("latent_dim", 32)(c) == pytest.approx(0.1 - 0.2)
    assert claims.spearman("latent_dim")(c) > 0.8


@pytest.mark.parametrize("side,lo,hi,expected", [(">", 0.1, 0.5, "supports"), (">", -0.5, -0.1, "contradicts"),
                                                 (">", -0.1, 0.5, "cannot tell"), ("<", 0.6, 0.9, "contradicts"),
                                                 ("<", -0.2, -0.1, "supports"), (">", np.nan, 1.0, "cannot tell")])
def test_verdict_reads_the_interval_against_the_threshold(side, lo, hi, expected):
    assert claims.verdict(side, 0.0, lo, hi) == expected


def test_a_claim_that_holds_is_supported_and_its_opposite_contradicted():
    holds = trials(80, lambda p: 1.0 if p["w_pred_latent"] < 0.5 else -1.0)
    assert run("w2_low_beats", holds)["verdict"] == "supports"
    assert run("w2_low_better", holds)["verdict"] == "supports"
    opposite = trials(80, lambda p: -1.0 if p["w_pred_latent"] < 0.5 else 1.0)
    r = run("w2_low_better", opposite)
    assert r["verdict"] == "contradicts" and r["ci"][1] < 0


def test_noise_alone_on_few_trials_cannot_tell():
    r = run("w2_low_better", trials(12, lambda p: 0.0, noise=1.0, seed=3))
    assert r["verdict"] == "cannot tell" and r["ci"][0] < 0 < r["ci"][1]


def test_no_effect_claims_need_the_interval_below_the_margin():
    flat = trials(90, lambda p: 0.5, noise=0.1)
    assert run("depth_flat", flat)["verdict"] == "supports"
    steep = trials(90, lambda p: 2.0 * (p["hidden_layers"] - 2), noise=0.1)
    assert run("depth_flat", steep)["verdict"] == "contradicts"


def test_the_importance_claim_finds_the_hyperparameter_the_mean_depends_on():
    df = trials(60, lambda p: 4.0 * p["w_pred_latent"], noise=0.1)
    r = run("w2_most_important", df, reps=40)
    assert r["verdict"] == "supports" and r["value"] > 0.3
    r = run("w2_most_important", trials(60, lambda p: (p["latent_dim"] - 40) / 8, noise=0.1), reps=40)
    assert r["verdict"] == "contradicts"


def test_a_hyperparameter_the_sweep_does_not_vary_cannot_tell():
    df = trials(30, lambda p: 0.0)
    df["hidden_layers"] = 2
    r = run("depth_flat", df)
    assert r["verdict"] == "cannot tell" and "hidden_layers does not vary" in r["why"]


def test_check_all_has_a_row_per_claim_and_view():
    df = trials(40, lambda p: 0.0)
    df["z_mean[A-v0]"], df["z_std[A-v0]"] = df["z_mean"], df["z_std"]
    df["z_mean[B-v0]"], df["z_std[B-v0]"] = -df["z_mean"], df["z_std"]
    out = claims.check_all(df, PARAMS, envs=["A-v0", "B-v0"], reps=20)
    assert len(out) == 3 * len(claims.CLAIMS)
    assert list(dict.fromkeys(out["env"])) == ["all", "A-v0", "B-v0"]
    a = out[(out["env"] == "A-v0") & (out["claim"] == "w2_low_beats")]["value"].iloc[0]
    b = out[(out["env"] == "B-v0") & (out["claim"] == "w2_low_beats")]["value"].iloc[0]
    assert a == pytest.approx(-b)
