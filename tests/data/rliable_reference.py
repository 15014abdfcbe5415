"""How the reference numbers of tests/test_stats.py were made, with the real rliable (NOT run by the tests).

rliable 1.2.0 cannot be a dependency of kippo (it needs arch < 8, arch 7.2 does not import under
pandas 3, arch 8 rejects the random_state=None rliable passes), so it ran in a throwaway venv outside
the repository:

    uv venv /tmp/rl_env --python 3.11
    uv pip install --python /tmp/rl_env/bin/python rliable==1.2.0 arch==7.2.0 "pandas<3" "numpy<2.3" scipy
    # resolved: rliable 1.2.0, arch 7.2.0, pandas 2.3.3, numpy 2.2.6, scipy 1.17.1
    OMP_NUM_THREADS=1 /tmp/rl_env/bin/python tests/data/rliable_reference.py

Its printed output is pasted as literals into tests/test_stats.py.

Seeding: rliable's StratifiedBootstrap / StratifiedIndependentBootstrap draw their indices with the
global `np.random.choice` (their `random_state` argument reaches arch only, which never uses it for
these indices), so each interval below is seeded with `np.random.seed(seed)` right before it. Every
interval is computed with two seeds (0 and 1) at reps=50,000 (rliable's default for
get_interval_estimates): the difference between the two is rliable's own Monte-Carlo variation,
which the tests use to size their tolerance.
"""

import pprint
import time

import numpy as np
from rliable import library as rly
from rliable import metrics

# The fixture of tests/test_stats.py: method X has 5 runs, method Y 4 runs, 3 tasks.
# Ties between the methods: task 1 (X[2,1] == Y[2,1] == 3.1), task 2 (X[0,2] == Y[3,2] == 0.5);
# tau = 3.1 of the profile equals a score (strict ">").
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

# docs/results/Hopper-v4/compare_runs.csv: final_ewma of seeds 1..4.
HOPPER_PPO = np.array([2385.35, 2397.53, 2226.08, 2745.19])
HOPPER_KIPPO = np.array([1852.17, 1903.22, 2473.35, 1995.71])

REPS = 50_000
SEEDS = (0, 1)


def iqm(s):
    return np.array([metrics.aggregate_iqm(s)])


def mean(s):
    return np.array([metrics.aggregate_mean(s)])


def poi(x, y):
    return np.array([metrics.probability_of_improvement(x, y)])


def interval(score, func, seed):
    """95 % percentile interval of `func` (score: one matrix, or a list of two resampled independently)."""
    np.random.seed(seed)
    _, ci = rly.get_interval_estimates({"k": score}, func, reps=REPS)
    return ci["k"].ravel().tolist()  # [lower, upper]


def profile_interval(score, seed):
    np.random.seed(seed)
    _, cis = rly.create_performance_profile({"k": score}, TAUS, reps=REPS)
    return cis["k"].tolist()  # [[lower per tau], [upper per tau]]


def main():
    t0 = time.time()
    hx, hy = HOPPER_KIPPO[:, None], HOPPER_PPO[:, None]  # [runs, 1 task]
    profiles, _ = rly.create_performance_profile({"X": X, "Y": Y}, TAUS, reps=10)  # point values only
    point = {
        "iqm_x": float(metrics.aggregate_iqm(X)), "iqm_y": float(metrics.aggregate_iqm(Y)),
        "mean_x": float(metrics.aggregate_mean(X)), "mean_y": float(metrics.aggregate_mean(Y)),
        "poi_xy": float(metrics.probability_of_improvement(X, Y)),
        "poi_yx": float(metrics.probability_of_improvement(Y, X)),
        "poi_xx": float(metrics.probability_of_improvement(X, X)),
        "profile_x": profiles["X"].tolist(), "profile_y": profiles["Y"].tolist(),
        "hopper_poi_kippo_ppo": float(metrics.probability_of_improvement(hx, hy)),
        "hopper_iqm_kippo": float(metrics.aggregate_iqm(hx)), "hopper_iqm_ppo": float(metrics.aggregate_iqm(hy)),
        "hopper_mean_kippo": float(metrics.aggregate_mean(hx)), "hopper_mean_ppo": float(metrics.aggregate_mean(hy)),
    }
    print("POINT =", pprint.pformat(point, width=110, sort_dicts=False), flush=True)

    intervals = {}
    for seed in SEEDS:
        intervals[seed] = {
            "iqm_x": interval(X, iqm, seed), "iqm_y": interval(Y, iqm, seed),
            "mean_x": interval(X, mean, seed), "mean_y": interval(Y, mean, seed),
            "poi_xy": interval([X, Y], poi, seed),
            "profile_x": profile_interval(X, seed),
            "hopper_poi_kippo_ppo": interval([hx, hy], poi, seed),
            "hopper_iqm_kippo": interval(hx, iqm, seed), "hopper_iqm_ppo": interval(hy, iqm, seed),
            "hopper_mean_kippo": interval(hx, mean, seed), "hopper_mean_ppo": interval(hy, mean, seed),
        }
        print(f"# seed {seed} done after {time.time() - t0:.0f} s", flush=True)
    print(f"INTERVALS_REPS = {REPS}")
    print("INTERVALS =", pprint.pformat(intervals, width=110, sort_dicts=False))


if __name__ == "__main__":
    main()
