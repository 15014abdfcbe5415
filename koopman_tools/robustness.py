"""How gracefully does a trained agent degrade under sensor and actuator noise, and does its latent
model still predict when its encoder sees noisy observations?

    a = audit("zoo:Hopper-v4/kippo", sigmas=SIGMAS, episodes=10, seed=0)
    b = audit("zoo:Hopper-v4/ppo", ...)          # same seeds, same noise draws
    c = compare(a, b)                            # per kind and sigma: who keeps more of its return

For each noise size sigma the deterministic policy (its mean action) runs `episodes` episodes,
episode i reset with seed + i, under one of two kinds of noise:

- "obs": x_n + sigma * z is what the networks see, with x_n the observation after the frozen
  normalisation and its [-10, 10] clip and z ~ N(0, I); units are the normalised ones (sigma 0.1
  is a tenth of that dimension's training-time std). The noisy value is clipped to [-10, 10] once
  more, so the networks never see a value outside the range they were trained on: the audit
  measures sensitivity to noise, not extrapolation (the re-clip only touches entries within a
  few sigma of the clip, where the env had already saturated the reading). The env is untouched.
- "action": u + sigma * h * z is what the env receives, before its action box clip, with u the
  policy's unclipped mean action and h the box's half-width per dimension ((high - low) / 2), so
  sigma is a fraction of the action range in every env (the same as action units where the box is
  [-1, 1]: all zoo envs but InvertedPendulum's [-3, 3]). Where the policy saturates, the clip
  absorbs part of the noise, as it would on a real actuator.

Reproducible: episode i draws its noise from its own generator, seeded with (seed, kind, i), so
two calls give identical numbers and an episode's draws do not depend on when the others end.
The draws z are the same for every sigma and for every agent on the same env (common random
numbers: a pair's comparison is not blurred by different noise). One network call per step
serves all running episodes and computes what kippo eval computes for each, bit for bit
(kippo.agent.policy.FrozenPolicy's torch backend), so the sigma = 0 row is `kippo eval`'s returns. Each episode has a fresh env
(kippo eval resets one env again and again, which for an env that does not reset cleanly, e.g.
BipedalWalker-v3, makes an episode depend on those before it: there sigma = 0 equals
`kippo eval` of each episode alone).

The latent model's CTE(h_max) under observation noise (thesis Eq. 4.2, kippo.algo.metrics) is
scored on the windows of the noise-free rollout: each window's start x_t gets the same kind of
noise (re-clipped) before phi_x encodes it, the latent state is rolled forward with K, B and the
applied actions, and the decoded prediction is compared with the clean x_{t+1..t+h_max}. So the
column isolates what noise on the encoder's input does to the prediction, on the same windows at
every sigma (not where a noisy policy happens to go); the targets stay clean because the question
is how far off the true future the model is. It scores every episode (no held-out split: the
model never saw these rollouts), so it differs from the inspect report's test-episode CTE. PPO
checkpoints have no latent model: their CTE is None.

Intervals are 95 % bootstrap percentile intervals over episodes (kippo.experiments.stats). The
"retained" fraction is 1 + (R_i(sigma) - R_i(0)) / |mean R(0)| averaged over episodes i (so
mean R(sigma) / mean R(0) for a positive noise-free return); its interval resamples the per-episode
changes, pairing each episode with its own noise-free run (same reset seed) and treating the
noise-free mean as fixed.
"""

from __future__ import annotations

import math
import time
from typing import Optional, Sequence, Union

import numpy as np

from kippo.algo.metrics import cte, step_errors
from kippo.config import check_seed
from kippo.envs import OBS_CLIP
from kippo.agent.evaluate import EVAL_SEED
from kippo.errors import ConfigError
from kippo.experiments.stats import mean as stats_mean
from kippo.experiments.stats import stratified_bootstrap_ci
from koopman_tools.figures import plain
from koopman_tools.loading import LoadedModel, load
from koopman_tools.trajectories import run_lockstep, to_trajectories
from koopman_tools.windows import make_windows

SIGMAS = (0.0, 0.01, 0.03, 0.1, 0.3)
KINDS = ("obs", "action")
_STREAM = {"obs": 0, "action": 1, "cte": 2}  # the second word of each noise generator's seed
CI_SIZE = 0.95
BOOTSTRAP_REPS = 10_000


# ---- input checks -------------------------------------------------------------------------------

def check_sigmas(sigmas: Sequence[float]) -> tuple[float, ...]:
    """The noise sizes to run: finite and >= 0 (ConfigError otherwise), sorted, duplicates
    dropped, 0 always included (every "retained" figure is relative to the noise-free run)."""
    vals = [float(s) for s in sigmas]
    bad = [s for s in vals if not (math.isfinite(s) and s >= 0)]
    if bad:
        raise ConfigError(f"--noise-sigmas {' '.join(map(str, bad))}: noise sizes must be finite and >= 0")
    return tuple(sorted(set(vals) | {0.0}))


def check_pair(a: LoadedModel, b: LoadedModel) -> None:
    """ConfigError unless the two checkpoints act on the same task (env id, env kwargs,
    observation and action dims): only then do the same reset seeds and noise draws pair their
    episodes."""
    fa = (a.env_id, a.env_kwargs, a.obs_dim, a.act_dim)
    fb = (b.env_id, b.env_kwargs, b.obs_dim, b.act_dim)
    if fa != fb:
        raise ConfigError(f"--against {b.path!r}: its env {b.env_id} (kwargs {b.env_kwargs}, obs/act dims "
                          f"{b.obs_dim}/{b.act_dim}) is not the checkpoint's {a.env_id} (kwargs {a.env_kwargs}, "
                          f"obs/act dims {a.obs_dim}/{a.act_dim}); compare agents of the same env")


# ---- noise and rollouts -------------------------------------------------------------------------

def noise_rng(seed: int, kind: str, episode: int = 0) -> np.random.Generator:
    """The generator of one episode's noise of one kind ("obs", "action"; "cte" for the window
    starts): seeded with (seed, kind, episode), independent of sigma and of the agent."""
    return np.random.default_rng([int(seed), _STREAM[kind], int(episode)])


def action_half_width(model: LoadedModel) -> np.ndarray:
    """(high - low) / 2 per action dimension: the unit of the action noise."""
    return (model.action_high.astype(np.float64) - model.action_low.astype(np.float64)) / 2


def perturb_observation(x_norm: np.ndarray, sigma: float, z: np.ndarray) -> np.ndarray:
    """x_n + sigma z, re-clipped to the normalisation's [-10, 10] (see the module docstring),
    float32 as the networks take it; sigma = 0 returns x_n itself."""
    if sigma == 0:
        return x_norm
    return np.clip(np.asarray(x_norm, dtype=np.float64) + sigma * z, -OBS_CLIP, OBS_CLIP).astype(np.float32)


def noisy_actor(model: LoadedModel, kind: str, sigma: float, episodes: int, seed: int):
    """act(raw_obs [m, d], episode indices [m]) -> unclipped actions [m, A] for run_lockstep
    (indexed=True): the deterministic policy (model.policy(episodes): the running episodes' slices) with
    the noise of `kind` drawn from each episode's own generator."""
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r}: choose from {', '.join(KINDS)}")
    policy = model.policy(episodes)  # episode i in trial slice i: sigma = 0 is kippo eval, bit for bit
    rngs = [noise_rng(seed, kind, i) for i in range(episodes)]
    scale = sigma * action_half_width(model)
    draw = lambda active, dim: np.stack([rngs[i].standard_normal(dim) for i in active])  # noqa: E731

    def act(raw_obs: np.ndarray, active: list) -> np.ndarray:
        x = model.normalize(raw_obs)  # elementwise: row i is what Policy normalises
        if kind == "obs" and sigma > 0:
            x = perturb_observation(x, sigma, draw(active, x.shape[1]))
        a = policy.mean_action(x, active).astype(np.float64)  # ended episodes' slices idle
        if kind == "action" and sigma > 0:
            a = a + scale * draw(active, a.shape[1])
        return a
    return act


def noisy_rollout(model: LoadedModel, kind: str, sigma: float, episodes: int = 10, seed: int = 0,
                  max_steps: Optional[int] = None, progress: bool = False) -> list[dict]:
    """run_lockstep's per-episode records (raw observations, applied and policy actions,
    rewards, ...) of the deterministic policy under noise `kind` of size sigma."""
    act = noisy_actor(model, kind, sigma, episodes, seed)
    return run_lockstep(model, act, episodes, seed, max_steps, progress=progress, indexed=True)


# ---- the numbers --------------------------------------------------------------------------------

def mean_ci(values: np.ndarray, seed: int = 0) -> list[float]:
    """95 % stratified-bootstrap percentile interval of the mean over episodes (one task)."""
    _, ci = stratified_bootstrap_ci(stats_mean, np.asarray(values, dtype=np.float64), reps=BOOTSTRAP_REPS,
                                    size=CI_SIZE, seed=seed)
    return [float(ci[0]), float(ci[1])]


def retained(returns: np.ndarray, clean: np.ndarray) -> Optional[np.ndarray]:
    """Per episode, 1 + (R_i(sigma) - R_i(0)) / |mean R(0)|: its mean is the fraction of the
    noise-free return kept (None when the noise-free mean is 0: no scale to measure against)."""
    m0 = float(np.mean(clean))
    if m0 == 0:
        return None
    return 1 + (np.asarray(returns, dtype=np.float64) - clean) / abs(m0)


def episode_return(rewards) -> float:
    """The rewards summed one by one in step order, as kippo.agent.evaluate.evaluate sums them (numpy's
    pairwise sum differs in the last bit, and the sigma = 0 row is meant to be eval's numbers)."""
    total = 0.0
    for r in rewards:
        total += float(r)
    return total


def return_row(sigma: float, recs: list[dict], clean: np.ndarray, seed: int) -> dict:
    """One table row: the per-episode returns and lengths, their mean, std, interval and the
    retained fraction with its (paired) interval."""
    R = np.array([episode_return(r["rewards"]) for r in recs])
    kept = retained(R, clean)
    return {"sigma": sigma, "returns": R.tolist(), "lengths": [len(r["rewards"]) for r in recs],
            "mean": float(R.mean()), "std": float(R.std()), "ci": mean_ci(R, seed),
            "retained": None if kept is None else float(kept.mean()),
            "retained_ci": None if kept is None else mean_ci(kept, seed), "cte": None, "cte_per_episode": None}


def noisy_cte(model: LoadedModel, windows, sigma: float, seed: int) -> tuple[float, list[float]]:
    """CTE(H) of the learned model (H = the windows' horizon) when phi_x encodes noisy window
    starts and the targets stay clean (module docstring): over all windows, and per episode."""
    x0 = windows.states[:, 0].astype(np.float32)
    x0 = perturb_observation(x0, sigma, noise_rng(seed, "cte").standard_normal(x0.shape))
    _, x_hat = model.predict(x0, windows.actions)
    target = windows.states[:, 1:]
    per_episode = []
    for e in np.unique(windows.episode):
        m = windows.mask * (windows.episode == e)[:, None]
        per_episode.append(cte(step_errors(x_hat, target, m)))
    return cte(step_errors(x_hat, target, windows.mask)), per_episode


def audit(checkpoint: Union[str, LoadedModel], sigmas: Sequence[float] = SIGMAS, episodes: int = 10,
          seed: int = EVAL_SEED,
          h_max: int = 20, max_steps: Optional[int] = None, label: Optional[str] = None, progress: bool = False,
          allow_env_module=()) -> dict:
    """The robustness audit of one checkpoint (file, run directory, zoo name or LoadedModel):
    for each kind ("obs", "action") a row per sigma (return_row), the "obs" rows with the latent
    model's CTE(h_max) under that noise (None for PPO). sigma = 0 runs once and serves both kinds.
    `max_steps` caps an episode (tests); `label` names the agent in tables and plots (default:
    its algo). Plain data (JSON-ready): see the module docstring for every definition."""
    if episodes < 1:
        raise ConfigError(f"--episodes {episodes}: audit at least one episode")
    if h_max < 1:
        raise ConfigError(f"--h-max {h_max}: must be a positive integer")
    check_seed(seed)
    sigmas = check_sigmas(sigmas)
    model = checkpoint if isinstance(checkpoint, LoadedModel) else load(checkpoint, allow_env_module=allow_env_module)
    t0 = time.perf_counter()
    clean_recs = noisy_rollout(model, "obs", 0.0, episodes, seed, max_steps, progress)
    clean = np.array([episode_return(r["rewards"]) for r in clean_recs])
    rows: dict = {k: [] for k in KINDS}
    for kind in KINDS:
        for s in sigmas:
            recs = clean_recs if s == 0 else noisy_rollout(model, kind, s, episodes, seed, max_steps, progress)
            rows[kind].append(return_row(s, recs, clean, seed))
    if model.has_latent_model:
        w = make_windows(to_trajectories(model, clean_recs, seed), h_max)
        for row in rows["obs"]:
            row["cte"], row["cte_per_episode"] = noisy_cte(model, w, row["sigma"], seed)
    return {"checkpoint": model.path, "name": model.name, "label": label or model.algo, "env_id": model.env_id,
            "env_kwargs": model.env_kwargs, "algo": model.algo, "has_latent_model": model.has_latent_model,
            "episodes": episodes, "seed": seed, "sigmas": list(sigmas), "h_max": h_max, "max_steps": max_steps,
            "action_half_width": action_half_width(model).tolist(), "obs_clip": OBS_CLIP,
            **rows, "wall_s": time.perf_counter() - t0}


def compare(a: dict, b: dict, seed: int = 0) -> dict:
    """Agent a against agent b (two audits with the same env, sigmas, episodes and seed): per
    kind and sigma, the difference of their retained fractions, mean over episodes of
    kept_a,i - kept_b,i (episode i of both starts from the same reset seed and sees the same noise
    draws), its 95 % bootstrap interval, and the verdict: a's label when the interval lies above
    0 (a keeps more of its return), b's when below, None when it holds 0 (no difference shown)."""
    for key in ("env_id", "sigmas", "episodes", "seed"):
        if a[key] != b[key]:
            raise ValueError(f"compare: the audits differ in {key} ({a[key]!r} vs {b[key]!r}): their episodes "
                             "do not pair")
    out: dict = {"a": a["label"], "b": b["label"], "env_id": a["env_id"]}
    for kind in KINDS:
        ca, cb = (np.asarray(x[kind][0]["returns"]) for x in (a, b))
        rows = []
        for ra, rb in zip(a[kind], b[kind]):
            ka, kb = retained(np.asarray(ra["returns"]), ca), retained(np.asarray(rb["returns"]), cb)
            row = {"sigma": ra["sigma"], "retained_a": ra["retained"], "retained_b": rb["retained"],
                   "difference": None, "ci": None, "verdict": None}
            if ka is not None and kb is not None:
                d = ka - kb
                row["difference"], row["ci"] = float(d.mean()), mean_ci(d, seed)
                row["verdict"] = a["label"] if row["ci"][0] > 0 else (b["label"] if row["ci"][1] < 0 else None)
            rows.append(row)
        out[kind] = rows
    return out


def verdict_text(c: dict, kind: str, sigma: float) -> str:
    """One plain sentence on compare's row (kind, sigma)."""
    row = next(r for r in c[kind] if r["sigma"] == sigma)
    what = {"obs": "observation", "action": "action"}[kind]
    if row["difference"] is None:
        return f"{what} noise {sigma:g}: no noise-free return to measure against"
    lo, hi = row["ci"]
    nums = (f"{c['a']} keeps {100 * row['retained_a']:.0f} %, {c['b']} {100 * row['retained_b']:.0f} %, "
            f"difference {100 * row['difference']:+.0f} points [{100 * lo:+.0f}, {100 * hi:+.0f}]")
    if row["verdict"] is None:
        return f"{what} noise {sigma:g}: {nums}: the interval holds 0, no difference shown"
    loser = c["b"] if row["verdict"] == c["a"] else c["a"]
    return f"{what} noise {sigma:g}: {nums}: {row['verdict']} degrades more gracefully than {loser}"


# ---- the figure ---------------------------------------------------------------------------------

def _draw(axes, audits: Sequence[dict]) -> None:
    """Three panels on `axes`: return vs sigma under observation noise, under action noise (mean
    and 95 % interval per agent), and the latent CTE under observation noise."""
    markers = "osD^v"
    for j, a in enumerate(audits):
        st = dict(color=f"C{j}", marker=markers[j % len(markers)], capsize=3, lw=1.4, markersize=4, label=a["label"])
        for ax, kind in zip(axes[:2], KINDS):
            rows = a[kind]
            m = np.array([r["mean"] for r in rows])
            ci = np.array([r["ci"] for r in rows])
            ax.errorbar([r["sigma"] for r in rows], m, yerr=np.abs(ci.T - m), **st)
        if a["has_latent_model"]:
            rows = [r for r in a["obs"] if r["cte"] is not None]
            axes[2].plot([r["sigma"] for r in rows], [r["cte"] for r in rows], color=st["color"],
                         marker=st["marker"], lw=1.4, markersize=4, label=a["label"])
    sig = audits[0]["sigmas"]
    titles = ("observation noise (normalised units)", "action noise (half-widths of the action box)",
              f"latent model, CTE({audits[0]['h_max']}) under observation noise")
    ylabels = ("return (mean, 95 % CI)", "return (mean, 95 % CI)", "CTE (normalised units)")
    for ax, t, yl in zip(axes, titles, ylabels):
        ax.set_xscale("symlog", linthresh=max(min([s for s in sig if s > 0], default=0.01), 1e-6))
        ax.set_xticks(sig)
        ax.set_xticklabels([f"{s:g}" for s in sig], fontsize=7)
        ax.set(xlabel="σ", ylabel=yl, title=t)
        ax.title.set_fontsize(8)
        ax.grid(alpha=0.3)
    if not any(a["has_latent_model"] for a in audits):
        axes[2].text(0.5, 0.5, "no latent model (PPO)", ha="center", va="center", transform=axes[2].transAxes)
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)


def robustness_figure(audits: Sequence[dict], title: str = ""):
    """The matplotlib Figure plot_robustness saves: one row of three panels (see _draw)."""
    from matplotlib.figure import Figure  # lazy heavy dep: only the plots need matplotlib

    fig = Figure(figsize=(13, 3.8))
    _draw(fig.subplots(1, 3), audits)
    fig.suptitle(plain(title or audits[0]["env_id"]) + f"  ({audits[0]['episodes']} episodes per point, "
                 f"seeds {audits[0]['seed']}…)", fontsize=9)
    fig.tight_layout()
    return fig


def plot_robustness(audits: Sequence[dict], path: str, title: str = "") -> str:
    robustness_figure(audits, title).savefig(path, dpi=110)
    return path


def plot_robustness_grid(groups: dict, path: str) -> str:
    """One row per group (e.g. env -> [KIPPO audit, PPO audit]), three panels each (see _draw)."""
    from matplotlib.figure import Figure  # lazy heavy dep: only the plots need matplotlib

    fig = Figure(figsize=(13, 3.3 * len(groups)))
    axes = np.atleast_2d(fig.subplots(len(groups), 3, squeeze=False))
    for row, (name, audits) in zip(axes, groups.items()):
        _draw(row, audits)
        row[0].set_ylabel(f"{plain(name)}\nreturn (mean, 95 % CI)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path
