"""kippo.experiments.stats against the real rliable 1.2.0 and against hand-computed cases.

The RLIABLE_* literals are the printed output of tests/data/rliable_reference.py (run once in a venv
outside the repo; see its docstring). Point estimates must equal rliable's to 1e-12.

Interval tolerance: the bootstrap distributions of these tiny fixtures are discrete (4-5 runs per
task), so an endpoint either sits on a plateau (the same value for any seed) or moves between
neighbouring atoms. rliable's own two seeds at 50,000 resamples differ in one endpoint only
(mean_x's upper, 1.7733 vs 1.7667: 2.0 % of the interval's width); over 30 seeds, our endpoints at
the default 10,000 resamples deviated from their mean by at most 4.1 % of the width (iqm_y; 0 % for
every Hopper interval). So ours (seed 0, 10,000 resamples) must lie within 6 % of rliable's width of
rliable's seed-0 endpoint (REL_TOL). A wrong definition shows beyond that where it matters here:
resampling whole runs (rows) instead of within each task moves iqm_x, mean_x and P(X > Y) by 10-20 %
of the width, ignoring the tasks altogether by over 100 %; the per-task resampling is also checked
directly (test_resampling_stays_within_each_task_and_keeps_the_run_counts).
"""

import numpy as np
import pytest
import scipy.stats

from kippo.experiments import stats as st

# ---- the fixture of tests/data/rliable_reference.py --------------------------------------------
# X: 5 runs, Y: 4 runs, 3 tasks; ties X[2,1] == Y[2,1] and X[0,2] == Y[3,2]; tau 3.1 equals a score
X = np.array([[1.2, 3.4, 0.5],
              [0.8, 2.9, 0.7],
              [1.5, 3.1, 0.2],
              [1.1, 2.5, 0.9],
              [0.9, 3.8, 0.6]])
Y = np.array([[1.0, 3.0, 0.4],
              [0.7, 2.8, 0.8],
              [1.3, 3.1, 0.3],
              [0.6, 2.6, 0.5]])
TAUS = np.array([0.5, 1.0, 2.9, 3.1])
# docs/results/Hopper-v4/compare_runs.csv, final_ewma of seeds 1..4
HOPPER_PPO = np.array([2385.35, 2397.53, 2226.08, 2745.19])
HOPPER_KIPPO = np.array([1852.17, 1903.22, 2473.35, 1995.71])

# ---- printed by tests/data/rliable_reference.py (rliable 1.2.0, arch 7.2.0, numpy 2.2.6) ---------
RLIABLE_POINT = {
    'iqm_x': 1.3888888888888888,
    'iqm_y': 1.1666666666666667,
    'mean_x': 1.6066666666666667,
    'mean_y': 1.425,
    'poi_xy': 0.6666666666666666,
    'poi_yx': 0.3333333333333333,
    'poi_xx': 0.5,
    'profile_x': [0.8666666666666667, 0.5333333333333333, 0.2, 0.13333333333333333],
    'profile_y': [0.75, 0.4166666666666667, 0.16666666666666666, 0.0],
    'hopper_poi_kippo_ppo': 0.1875,
    'hopper_iqm_kippo': 1949.4650000000001,
    'hopper_iqm_ppo': 2391.44,
    'hopper_mean_kippo': 2056.1125,
    'hopper_mean_ppo': 2438.5375,
}
RLIABLE_INTERVALS_REPS = 50_000
RLIABLE_INTERVALS = {  # {seed: {name: [lower, upper]}}, profile_x: [[lower per tau], [upper per tau]]
    0: {
        'iqm_x': [1.2444444444444445, 1.5666666666666667],
        'iqm_y': [0.9833333333333334, 1.3666666666666665],
        'mean_x': [1.4466666666666665, 1.7733333333333332],
        'mean_y': [1.3, 1.55],
        'poi_xy': [0.43333333333333335, 0.875],
        'profile_x': [[0.7333333333333333, 0.4, 0.06666666666666667, 0.0],
                      [1.0, 0.6666666666666666, 0.3333333333333333, 0.26666666666666666]],
        'hopper_poi_kippo_ppo': [0.0, 0.5625],
        'hopper_iqm_kippo': [1852.17, 2473.35],
        'hopper_iqm_ppo': [2226.08, 2745.19],
        'hopper_mean_kippo': [1877.6950000000002, 2330.8175],
        'hopper_mean_ppo': [2268.9425, 2655.23],
    },
    1: {
        'iqm_x': [1.2444444444444445, 1.5666666666666667],
        'iqm_y': [0.9833333333333334, 1.3666666666666665],
        'mean_x': [1.4466666666666665, 1.7666666666666668],
        'mean_y': [1.3, 1.55],
        'poi_xy': [0.43333333333333335, 0.875],
        'profile_x': [[0.7333333333333333, 0.4, 0.06666666666666667, 0.0],
                      [1.0, 0.6666666666666666, 0.3333333333333333, 0.26666666666666666]],
        'hopper_poi_kippo_ppo': [0.0, 0.5625],
        'hopper_iqm_kippo': [1852.17, 2473.35],
        'hopper_iqm_ppo': [2226.08, 2745.19],
        'hopper_mean_kippo': [1877.6950000000002, 2330.8175],
        'hopper_mean_ppo': [2268.9425, 2655.23],
    },
}

REL_TOL = 0.06  # of rliable's interval width, see the module docstring


def _close_interval(ours, ref, name):
    ours, ref = np.asarray(ours, dtype=float), np.asarray(ref, dtype=float)
    width = ref[1] - ref[0]  # [k] or scalar
    tol = REL_TOL * np.maximum(width, 1e-12)
    assert np.all(np.abs(ours - ref) <= tol + 1e-12), f"{name}: ours {ours.tolist()} rliable {ref.tolist()}"


# ---- point estimates -------------------------------------------------------------------------

def test_point_estimates_equal_rliable():
    ref = RLIABLE_POINT
    hk, hp = HOPPER_KIPPO, HOPPER_PPO
    ours = {
        "iqm_x": st.iqm(X), "iqm_y": st.iqm(Y), "mean_x": st.mean(X), "mean_y": st.mean(Y),
        "poi_xy": st.probability_of_improvement(X, Y), "poi_yx": st.probability_of_improvement(Y, X),
        "poi_xx": st.probability_of_improvement(X, X),
        "profile_x": st.performance_profile(X, TAUS), "profile_y": st.performance_profile(Y, TAUS),
        "hopper_poi_kippo_ppo": st.probability_of_improvement(hk, hp),
        "hopper_iqm_kippo": st.iqm(hk), "hopper_iqm_ppo": st.iqm(hp),
        "hopper_mean_kippo": st.mean(hk), "hopper_mean_ppo": st.mean(hp),
    }
    assert ours.keys() == ref.keys()
    for k in ref:
        np.testing.assert_allclose(ours[k], ref[k], rtol=0, atol=1e-12, err_msg=k)


def test_hand_computed_cases():
    # pairs of [1,2] vs [2,3]: (1,2) 0, (1,3) 0, (2,2) tie 1/2, (2,3) 0 -> 0.5 / 4
    assert st.probability_of_improvement([1, 2], [2, 3]) == 1 / 8
    assert st.probability_of_improvement([2, 3], [1, 2]) == 7 / 8
    # two tasks, 1 run vs 2: task 0 gives 1 (3 > 1, 3 > 2), task 1 gives 1/4 (5 = 5 ties: 1/2 of 2 pairs)
    assert st.probability_of_improvement([[3, 5]], [[1, 5], [2, 6]]) == (1 + 0.25) / 2
    # IQM: 8 values -> drop 2 each side -> mean(3, 4, 5, 6); 4 values -> mean of the middle two
    assert st.iqm(np.arange(1.0, 9.0).reshape(4, 2)) == 4.5
    assert st.iqm([1, 2, 3, 100]) == 2.5
    # mean of the per-task means (2 and 4), equal-run case
    assert st.mean([[1, 2], [3, 6]]) == 3.0
    # strict ">": 2 of [1, 2, 3, 4] lie above 2
    np.testing.assert_array_equal(st.performance_profile([1, 2, 3, 4], [0, 2, 4]), [1.0, 0.5, 0.0])


def test_probability_of_improvement_is_mann_whitney_u_and_complementary():
    rng = np.random.default_rng(3)
    x, y = rng.integers(0, 5, size=(7, 4)).astype(float), rng.integers(0, 5, size=(6, 4)).astype(float)  # ties
    u = [scipy.stats.mannwhitneyu(x[:, t], y[:, t], alternative="greater").statistic / 42 for t in range(4)]
    assert st.probability_of_improvement(x, y) == pytest.approx(np.mean(u), abs=1e-15)
    assert st.probability_of_improvement(x, y) + st.probability_of_improvement(y, x) == pytest.approx(1.0)
    assert st.probability_of_improvement(x, x) == 0.5


def test_dict_inputs_align_tasks_by_key():
    a = {"Hopper": HOPPER_KIPPO, "Walker": HOPPER_KIPPO[::-1] + 1}
    b = {"Walker": HOPPER_PPO, "Hopper": HOPPER_PPO}  # other order
    mat = np.stack([HOPPER_KIPPO, HOPPER_KIPPO[::-1] + 1], axis=1)
    assert st.iqm(a) == st.iqm(mat)
    assert st.probability_of_improvement(a, b) == st.probability_of_improvement(mat, np.stack([HOPPER_PPO] * 2, 1))
    assert st.compare_methods(a, b, reps=100)["tasks"] == ["Hopper", "Walker"]


# ---- intervals ---------------------------------------------------------------------------------

def test_intervals_match_rliable():
    ref = RLIABLE_INTERVALS[0]
    hk, hp = HOPPER_KIPPO[:, None], HOPPER_PPO[:, None]
    ours = {
        "iqm_x": st.stratified_bootstrap_ci(st.iqm, X)[1], "iqm_y": st.stratified_bootstrap_ci(st.iqm, Y)[1],
        "mean_x": st.stratified_bootstrap_ci(st.mean, X)[1], "mean_y": st.stratified_bootstrap_ci(st.mean, Y)[1],
        "poi_xy": st.stratified_bootstrap_ci(st.probability_of_improvement, X, Y)[1],
        "profile_x": st.performance_profile(X, TAUS, ci=True, reps=st.DEFAULT_REPS)[1],
        "hopper_poi_kippo_ppo": st.stratified_bootstrap_ci(st.probability_of_improvement, hk, hp)[1],
        "hopper_iqm_kippo": st.stratified_bootstrap_ci(st.iqm, hk)[1],
        "hopper_iqm_ppo": st.stratified_bootstrap_ci(st.iqm, hp)[1],
        "hopper_mean_kippo": st.stratified_bootstrap_ci(st.mean, hk)[1],
        "hopper_mean_ppo": st.stratified_bootstrap_ci(st.mean, hp)[1],
    }
    assert ours.keys() == ref.keys()
    for k in ref:
        _close_interval(ours[k], ref[k], k)


def test_rliable_seed_spread_is_below_the_tolerance():
    """The tolerance's premise: rliable's two seeds agree within it too."""
    for k in RLIABLE_INTERVALS[0]:
        _close_interval(RLIABLE_INTERVALS[1][k], RLIABLE_INTERVALS[0][k], f"rliable seed 1 vs 0, {k}")


def test_hopper_kippo_vs_ppo_as_the_issue_reports():
    """rliable: P(KIPPO > PPO) = 0.19, interval 0 to 0.56 on Hopper's 4 seeds."""
    r = st.compare_methods(HOPPER_KIPPO, HOPPER_PPO, seed=0)
    assert r["p_a_gt_b"] == 3 / 16  # KIPPO's 2473.35 beats 3 of PPO's 4 finals; nothing else wins
    assert r["p_a_gt_b_ci"] == (0.0, 9 / 16)
    assert RLIABLE_INTERVALS[0]["hopper_poi_kippo_ppo"] == [0.0, 0.5625]
    assert (r["n_tasks"], r["n_runs_a"], r["n_runs_b"]) == (1, 4, 4)
    assert r["iqm_a"] == pytest.approx(RLIABLE_POINT["hopper_iqm_kippo"], abs=1e-9)
    assert r["mean_b"] == pytest.approx(RLIABLE_POINT["hopper_mean_ppo"], abs=1e-9)
    _close_interval(r["iqm_a_ci"], RLIABLE_INTERVALS[0]["hopper_iqm_kippo"], "iqm_a_ci")
    _close_interval(r["mean_b_ci"], RLIABLE_INTERVALS[0]["hopper_mean_ppo"], "mean_b_ci")


def test_deterministic_given_the_seed():
    a = st.stratified_bootstrap_ci(st.probability_of_improvement, X, Y, reps=3000, seed=5)
    b = st.stratified_bootstrap_ci(st.probability_of_improvement, X, Y, reps=3000, seed=np.random.default_rng(5))
    assert a[0] == b[0]
    np.testing.assert_array_equal(a[1], b[1])
    c1 = st.stratified_bootstrap_ci(st.mean, X, reps=3000, seed=1)[1]
    c2 = st.stratified_bootstrap_ci(st.mean, X, reps=3000, seed=2)[1]
    assert not np.array_equal(c1, c2)
    assert st.compare_methods(X, Y, seed=4, reps=2000) == st.compare_methods(X, Y, seed=4, reps=2000)


def test_a_plain_function_gives_the_same_interval_as_the_vectorised_one():
    """A function of one [runs, tasks] resample (called per resample) sees the same resamples."""
    for fast, slow, args in ((st.iqm, lambda s: st.iqm(s), (X,)),
                             (st.probability_of_improvement, lambda x, y: st.probability_of_improvement(x, y), (X, Y))):
        p1, i1 = st.stratified_bootstrap_ci(fast, *args, reps=400, seed=9)
        p2, i2 = st.stratified_bootstrap_ci(slow, *args, reps=400, seed=9)
        assert p1 == pytest.approx(p2, abs=1e-12)
        np.testing.assert_allclose(i1, i2, rtol=0, atol=1e-12)


def test_resampling_stays_within_each_task_and_keeps_the_run_counts():
    seen = []

    def check(x, y):  # batched: [B, runs, tasks]
        seen.append((x.shape[1:], y.shape[1:]))
        for s, orig in ((x, X), (y, Y)):
            for t in range(orig.shape[1]):
                assert np.isin(s[:, :, t], orig[:, t]).all()
        return x[:, 0, 0]

    st.stratified_bootstrap_ci(check, X, Y, reps=500, seed=0, batched=True)
    assert seen[0] == ((5, 3), (4, 3)) and len(seen) == 2  # the point estimate and one chunk


def test_basic_method_reflects_the_percentiles():
    p, perc = st.stratified_bootstrap_ci(st.mean, X, reps=2000, seed=3)
    _, basic = st.stratified_bootstrap_ci(st.mean, X, reps=2000, seed=3, method="basic")
    np.testing.assert_allclose(basic, [2 * p - perc[1], 2 * p - perc[0]])


# ---- normalisation and the table row -----------------------------------------------------------

def test_pooled_minmax_normalisation():
    low, high = st.pooled_minmax(X, Y)
    np.testing.assert_array_equal(low, [0.6, 2.5, 0.2])
    np.testing.assert_array_equal(high, [1.5, 3.8, 0.9])
    nx, ny = st.normalise(X, low, high), st.normalise(Y, low, high)
    pooled = np.concatenate([nx, ny])
    np.testing.assert_allclose(pooled.min(0), 0.0, atol=1e-15)
    np.testing.assert_allclose(pooled.max(0), 1.0, atol=1e-15)
    assert st.normalise([2.0, 4.0], 2.0, 6.0).tolist() == [0.0, 0.5]
    # P(X > Y) compares within a task: unchanged by the normalisation
    assert st.probability_of_improvement(nx, ny) == st.probability_of_improvement(X, Y)


def test_compare_methods_row():
    r = st.compare_methods(X, Y, seed=0, reps=2000)
    assert (r["n_tasks"], r["n_runs_a"], r["n_runs_b"], r["reps"], r["size"]) == (3, 5, 4, 2000, 0.95)
    assert r["iqm_a"] == st.iqm(X) and r["mean_b"] == st.mean(Y)
    assert r["p_a_gt_b"] == st.probability_of_improvement(X, Y)
    assert r["mean_diff"] == pytest.approx(r["mean_a"] - r["mean_b"], abs=1e-12)
    for k in ("iqm_a", "iqm_b", "mean_a", "mean_b", "p_a_gt_b", "mean_diff"):
        lo, hi = r[f"{k}_ci"]
        assert lo <= r[k] <= hi, k


def test_mean_difference_by_hand():
    """a = 1, 2, 3 against b = 10, 10: the difference is 2 - 10 = -8. A resample of a has mean 1 (all
    three draws 1) with chance 1/27 = 3.7 % and mean 3 likewise, both above the 2.5 % tails, so the
    95 % percentile interval is exactly the extremes, -9 and -7 (b has no spread)."""
    r = st.compare_methods(np.array([1.0, 2.0, 3.0]), np.array([10.0, 10.0]), seed=0, reps=20000)
    assert r["mean_diff"] == -8.0
    assert r["mean_diff_ci"] == (-9.0, -7.0)


def test_the_difference_leaves_the_older_intervals_unchanged():
    """The difference's stream is a fourth child of the seed: the first three, and so every interval
    published before it was added, are the same draws as with three children."""
    r = st.compare_methods(X, Y, seed=3, reps=2000)
    ga, _, gp = np.random.default_rng(3).spawn(3)
    assert r["p_a_gt_b_ci"] == tuple(st.stratified_bootstrap_ci(st.probability_of_improvement, X, Y, reps=2000,
                                                                seed=gp)[1])
    assert r["iqm_a_ci"][0] == st.stratified_bootstrap_ci(st.iqm, X, reps=2000, seed=ga)[1][0]


def test_performance_profile_figure_draws_the_profiles_it_returns(tmp_path):
    """The figure's curves are stats.performance_profile on taus spanning the pooled scores; a
    method whose every run beats the other's ends up with a profile that is never below it."""
    from kippo.experiments.plots import performance_profiles

    a, b = np.array([1.0, 2.0, 3.0, 4.0]), np.array([3.5, 4.5, 5.0, 6.0])
    path = tmp_path / "profiles.png"
    out = performance_profiles([("one task", {"A": a, "B": b}), ("two tasks", {"A": X, "B": Y})], str(path),
                               n_taus=11)
    assert path.stat().st_size > 5000
    taus = out["one task"]["taus"]
    assert taus[0] < 1.0 and taus[-1] > 6.0 and len(taus) == 11
    prof_a, ci_a = out["one task"]["A"]
    np.testing.assert_array_equal(prof_a, st.performance_profile(a, taus))
    assert prof_a[0] == 1.0 and prof_a[-1] == 0.0
    assert np.all(out["one task"]["B"][0] >= prof_a)
    assert np.all(ci_a[0] <= prof_a + 1e-12) and np.all(prof_a <= ci_a[1] + 1e-12)
    np.testing.assert_array_equal(out["two tasks"]["A"][0], st.performance_profile(X, out["two tasks"]["taus"]))


def test_selection_effect_picks_the_best_mean_and_measures_it_on_the_fresh_seeds():
    picked = {"L16": [1.0, 2.0, 3.0], "L48": [4.0, 6.0, 8.0], "H1": [5.0, 5.0, 5.5]}
    fresh = [3.0, 5.0, 4.0, 4.0]
    r = st.selection_effect(picked, fresh, reps=4000, seed=1)
    assert r["best"] == "L48" and r["n_settings"] == 3
    assert r["picked_mean"] == 6.0 and r["fresh_mean"] == 4.0 and r["overstatement"] == 2.0
    assert list(r["rank_of_mean"]) == ["L48", "H1", "L16"]
    lo, hi = r["overstatement_ci"]
    # the extremes: all picked seeds at 4 and all fresh at 5 (-1); all picked at 8, all fresh at 3 (+5)
    assert -1.0 <= lo < 2.0 < hi <= 5.0
    # the interval is that of the two means' difference, resampled independently within each
    rng = np.random.default_rng(0)
    x, y = np.array(picked["L48"]), np.array(fresh)
    d = [rng.choice(x, 3).mean() - rng.choice(y, 4).mean() for _ in range(4000)]
    assert abs(lo - np.percentile(d, 2.5)) < 0.35 and abs(hi - np.percentile(d, 97.5)) < 0.35
    with pytest.raises(ValueError, match="at least one setting"):
        st.selection_effect({}, fresh)


# ---- errors ------------------------------------------------------------------------------------

@pytest.mark.parametrize("call, match", [
    (lambda: st.iqm(np.zeros((2, 2, 2))), r"\[runs\] or \[runs, tasks\]"),
    (lambda: st.iqm(np.zeros((0, 3))), "at least one run"),
    (lambda: st.iqm([1.0, np.nan]), "non-finite"),
    (lambda: st.probability_of_improvement(X, Y[:, :2]), "same tasks"),
    (lambda: st.probability_of_improvement({"a": [1, 2]}, {"b": [1, 2]}), "expected"),
    (lambda: st.probability_of_improvement({"a": [1, 2]}, np.ones((2, 1))), "all be dicts"),
    (lambda: st.iqm({"a": [1, 2], "b": [1, 2, 3]}), "same number of runs"),
    (lambda: st.iqm({"a": [[1, 2]]}), r"vector \[runs\]"),
    (lambda: st.performance_profile(X, [[1.0]]), "taus"),
    (lambda: st.stratified_bootstrap_ci(st.mean, X, size=95), "size"),
    (lambda: st.stratified_bootstrap_ci(st.mean, X, reps=0), "reps"),
    (lambda: st.stratified_bootstrap_ci(st.mean, X, method="bca"), "method"),
    (lambda: st.stratified_bootstrap_ci(st.mean), "at least one"),
    (lambda: st.normalise(X, [0, 0], [1, 1]), r"\[tasks\] = \[3\]"),
    (lambda: st.normalise(X, 1.0, 1.0), "high must exceed low"),
    (lambda: st.compare_methods(np.ones((4, 2)), np.ones((4, 3))), "same tasks"),
])
def test_shape_errors_are_clear(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_the_expected_best_of_n_equal_settings_is_the_normal_order_statistic():
    # E[max of n standard normals]: 0, 1/sqrt(pi), 3/(2 sqrt(pi)), and the tabled 1.0294 (4), 1.2672 (6)
    assert st.expected_max_of_normals(1) == 0.0
    assert st.expected_max_of_normals(2) == pytest.approx(1 / np.sqrt(np.pi), abs=1e-9)
    assert st.expected_max_of_normals(3) == pytest.approx(1.5 / np.sqrt(np.pi), abs=1e-9)
    assert st.expected_max_of_normals(4) == pytest.approx(1.029375, abs=1e-6)
    assert st.expected_max_of_normals(6) == pytest.approx(1.267206, abs=1e-6)
    # six equally good settings, 4 seeds of spread 300 each: the best mean is 300 / 2 * 1.2672 high
    assert st.null_overstatement(6, 4, 300.0) == pytest.approx(190.08, abs=0.01)
    assert st.null_overstatement(1, 4, 300.0) == 0.0
    # a simulation of the same pick agrees (mean of the best of six 4-seed means around a common 1000)
    rng = np.random.default_rng(0)
    best = (1000 + 300 * rng.standard_normal((20000, 6, 4))).mean(axis=2).max(axis=1)
    assert best.mean() - 1000 == pytest.approx(st.null_overstatement(6, 4, 300.0), abs=3.0)
    for bad in (dict(n_settings=0, n_seeds=4, sd=1.0), dict(n_settings=2.5, n_seeds=4, sd=1.0),
                dict(n_settings=6, n_seeds=0, sd=1.0), dict(n_settings=6, n_seeds=4, sd=-1.0)):
        with pytest.raises(ValueError, match="must be"):
            st.null_overstatement(**bad)


def test_the_lead_of_the_best_of_equal_settings_has_its_hand_computed_tail():
    # two settings: best - mean = |m1 - m2| / 2 with m1 - m2 ~ N(0, 2 sd^2 / k), so
    # P(lead >= t) = 2 (1 - Phi(2 t sqrt(k) / (sqrt(2) sd))); sd 300, k 4, t 150: 2 (1 - Phi(sqrt(2)))
    p = st.null_lead_pvalue(2, 4, 300.0, 150.0, draws=400_000, seed=1)
    assert p == pytest.approx(2 * (1 - scipy.stats.norm.cdf(np.sqrt(2))), abs=0.003)  # 0.1573
    # six settings: the mean lead is null_overstatement, so a lead at it is exceeded often, three times it rarely
    e = st.null_overstatement(6, 4, 300.0)
    assert 0.3 < st.null_lead_pvalue(6, 4, 300.0, e) < 0.6
    assert st.null_lead_pvalue(6, 4, 300.0, 3 * e) < 0.001
    assert st.null_lead_pvalue(6, 4, 300.0, 0.0) == 1.0
    assert st.null_lead_pvalue(6, 4, 300.0, 440.2, seed=3) == st.null_lead_pvalue(6, 4, 300.0, 440.2, seed=3)
    for bad, match in ((dict(n_settings=1), "n_settings"), (dict(n_seeds=0), "n_seeds"), (dict(sd=0.0), "sd")):
        kw = dict(n_settings=6, n_seeds=4, sd=300.0, lead=1.0) | bad
        with pytest.raises(ValueError, match=match):
            st.null_lead_pvalue(**kw)


def test_rank_correlation_hand_computed_and_its_paired_interval():
    from kippo.experiments.stats import rank_correlation
    # ranks x: 1 2 3 4, y: 2 1 4 3 -> d = (-1, 1, -1, 1), rho = 1 - 6 * 4 / (4 * 15) = 0.6
    r = rank_correlation([0.1, 0.2, 0.3, 0.4], [20.0, 10.0, 40.0, 30.0], reps=2000)
    assert r["rho"] == pytest.approx(0.6) and r["n"] == 4
    assert -1.0 <= r["rho_ci"][0] <= 0.6 <= r["rho_ci"][1] <= 1.0
    assert 0.0 < r["undefined"] < 0.2  # resamples of one repeated seed have no rho
    # a perfect monotone relation, whatever its shape: rho = -1 in every defined resample
    r = rank_correlation(np.arange(10.0), -np.exp(np.arange(10.0)), reps=500)
    assert r["rho"] == pytest.approx(-1.0) and r["rho_ci"] == pytest.approx((-1.0, -1.0))
    # pairs stay together: shuffling y against x breaks it
    rng = np.random.default_rng(0)
    r = rank_correlation(rng.normal(size=40), rng.normal(size=40), reps=2000)
    assert r["rho_ci"][0] < 0 < r["rho_ci"][1]
    # non-finite pairs are dropped (a diverged seed's CTE), too few pairs are an error
    assert rank_correlation([1, 2, np.nan, 3], [1, 2, 5, 3], reps=100)["n"] == 3
    with pytest.raises(ValueError, match="at least 3"):
        rank_correlation([1, 2], [2, 1])
    assert rank_correlation([1, 2, 3, 4], [1, 3, 2, 4], seed=5, reps=300) == \
        rank_correlation([1, 2, 3, 4], [1, 3, 2, 4], seed=5, reps=300)
