"""Roll out the saved policy and keep everything later analyses and the viewer need, in one
flat, episode-tagged table that saves to one .npz.

Rows are transitions t of all episodes concatenated: obs[t] -> action[t] -> next_obs[t]. The last
row of an episode has the real final observation as next_obs (never a reset observation), so
prediction windows built with `done` as the boundary never cross episodes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
from rich.progress import Progress

from koopman_tools.loading import LoadedModel

_ARRAYS = ("obs_raw", "obs", "next_obs_raw", "next_obs", "actions", "policy_actions", "rewards",
           "terminated", "truncated", "done", "episode", "step", "latents", "next_latents", "qpos", "qvel")


@dataclass
class Trajectories:
    """Transitions of `n_episodes` episodes, concatenated (T rows).

    obs_raw / next_obs_raw [T, d] f64: what the env returned; obs / next_obs [T, d] f32: the same
    normalised with the checkpoint's frozen statistics (what the policy and model see);
    actions [T, A] f32: as applied (clipped to the action box; what the env executed and what
    the trainer's latent model learns from); policy_actions [T, A]: the policy's unclipped output
    (they differ only where the policy saturates); rewards [T]; terminated / truncated / done [T] bool; episode, step [T] int;
    latents / next_latents [T, L] = phi_x(obs), phi_x(next_obs) (None for PPO checkpoints);
    qpos [T, nq], qvel [T, nv]: the MuJoCo state at obs[t], for replay (None for other envs)."""

    obs_raw: np.ndarray
    obs: np.ndarray
    next_obs_raw: np.ndarray
    next_obs: np.ndarray
    actions: np.ndarray
    policy_actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    done: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    latents: Optional[np.ndarray] = None
    next_latents: Optional[np.ndarray] = None
    qpos: Optional[np.ndarray] = None
    qvel: Optional[np.ndarray] = None
    meta: dict = field(default_factory=dict)
    """env_id, algo, dt, seed, deterministic, checkpoint"""

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def n_episodes(self) -> int:
        return int(self.episode.max()) + 1 if len(self.episode) else 0

    @property
    def episode_returns(self) -> np.ndarray:
        return np.bincount(self.episode, weights=self.rewards, minlength=self.n_episodes)

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.bincount(self.episode, minlength=self.n_episodes)

    def rows(self, episodes) -> np.ndarray:
        """Boolean row mask of the given episode indices."""
        return np.isin(self.episode, np.asarray(list(episodes), dtype=np.int64))

    def save(self, path: str) -> str:
        arrays = {k: getattr(self, k) for k in _ARRAYS if getattr(self, k) is not None}
        np.savez_compressed(path, **arrays, meta=np.array(json.dumps(self.meta, default=str)))
        return path

    @classmethod
    def load(cls, path: str) -> "Trajectories":
        with np.load(path, allow_pickle=False) as z:
            kw = {k: z[k] for k in _ARRAYS if k in z.files}
            meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
        return cls(**kw, meta=meta)


def _mujoco_data(env):
    u = env.unwrapped
    d = getattr(u, "data", None)
    return d if d is not None and hasattr(d, "qpos") and hasattr(d, "qvel") else None


_COLS = ("obs_raw", "next_obs_raw", "actions", "policy_actions", "rewards", "terminated", "truncated", "qpos", "qvel")


def run_lockstep(model: LoadedModel, act: Callable[..., np.ndarray], episodes: int, seed: int = 0,
                 max_steps: Optional[int] = None, record_state: bool = False, progress: bool = False,
                 indexed: bool = False) -> list[dict]:
    """Run `episodes` episodes side by side, one env each (episode i resets with seed + i), so the
    policy or controller is called once per step on all running episodes: act(raw_obs [n, d]) ->
    actions [n, A] (clipped to the action box here before the env sees them). An episode that ends
    stops while the others go on; `max_steps` caps an episode (it is then marked truncated).
    indexed=True calls act(raw_obs [n, d], episodes [n]) with each row's episode index, for a
    caller that keeps per-episode state (a noise stream of its own, so an episode's draws do not
    depend on when the others end). Returns one dict of per-step lists per episode (keys: _COLS; qpos/qvel when record_state and
    the env is MuJoCo)."""
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: run at least one episode")
    envs = [model.make_env() for _ in range(episodes)]
    mj = [_mujoco_data(e) if record_state else None for e in envs]
    obs = [e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]
    recs = [{k: [] for k in _COLS} for _ in range(episodes)]
    steps = [0] * episodes
    active = list(range(episodes))
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(f"rollout {model.env_id}", total=episodes)
        while active:
            batch = np.stack([obs[i] for i in active])
            a_pol = np.asarray(act(batch, list(active)) if indexed else act(batch), dtype=np.float32)
            a_pol = a_pol.reshape(len(active), -1)
            a = model.clip_action(a_pol)
            still = []
            for j, i in enumerate(active):
                r = recs[i]
                if mj[i] is not None:
                    r["qpos"].append(np.array(mj[i].qpos, dtype=np.float64))
                    r["qvel"].append(np.array(mj[i].qvel, dtype=np.float64))
                nxt, rew, term, trunc, _ = envs[i].step(a[j])
                steps[i] += 1
                if max_steps is not None and steps[i] >= max_steps and not term:
                    trunc = True
                for k, v in (("obs_raw", obs[i]), ("next_obs_raw", nxt), ("actions", a[j]), ("policy_actions", a_pol[j]),
                             ("rewards", float(rew)), ("terminated", bool(term)), ("truncated", bool(trunc))):
                    r[k].append(v)
                obs[i] = nxt
                if term or trunc:
                    bar.advance(task)
                else:
                    still.append(i)
            active = still
    for e in envs:
        e.close()
    return recs


def collect(model: LoadedModel, episodes: int = 10, seed: int = 0, deterministic: bool = True,
            max_steps: Optional[int] = None, progress: bool = True) -> Trajectories:
    """Run the saved policy for `episodes` episodes (side by side, see run_lockstep); episode i
    resets with seed + i, and sampled actions (deterministic=False) draw from a generator seeded
    with `seed`, so a rollout is reproducible. `max_steps` caps an episode (it is then marked
    truncated)."""
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: collect at least one episode")
    policy = model.policy(episodes, seed)  # episode i in trial slice i: its actions are kippo eval's
    recs = run_lockstep(model, lambda o, rows: policy.act(o, rows, deterministic), episodes, seed, max_steps,
                        record_state=True, progress=progress, indexed=True)
    return to_trajectories(model, recs, seed, deterministic)


def to_trajectories(model: LoadedModel, recs: list[dict], seed: int = 0, deterministic: bool = True) -> Trajectories:
    """run_lockstep's per-episode records -> one Trajectories (normalised with the frozen
    statistics, latents for KIPPO), for any act that ran them (collect's policy, a noisy one)."""
    episodes = len(recs)
    cat = lambda k, dtype=None: np.concatenate([np.asarray(r[k], dtype=dtype) for r in recs])  # noqa: E731
    obs_raw, next_raw = cat("obs_raw", np.float64), cat("next_obs_raw", np.float64)
    term, trunc = cat("terminated", bool), cat("truncated", bool)
    lengths = [len(r["rewards"]) for r in recs]
    has_mj = all(len(r["qpos"]) == n for r, n in zip(recs, lengths)) and any(lengths) and len(recs[0]["qpos"]) > 0
    traj = Trajectories(
        obs_raw=obs_raw, obs=model.normalize(obs_raw), next_obs_raw=next_raw, next_obs=model.normalize(next_raw),
        actions=cat("actions", np.float32), policy_actions=cat("policy_actions", np.float32),
        rewards=cat("rewards", np.float64), terminated=term, truncated=trunc, done=term | trunc,
        episode=np.repeat(np.arange(episodes, dtype=np.int64), lengths),
        step=np.concatenate([np.arange(n, dtype=np.int64) for n in lengths]),
        qpos=cat("qpos", np.float64) if has_mj else None, qvel=cat("qvel", np.float64) if has_mj else None,
        meta={"env_id": model.env_id, "env_kwargs": model.env_kwargs, "algo": model.algo, "dt": model.dt,
              "seed": seed, "deterministic": deterministic, "checkpoint": model.path},
    )
    if model.has_latent_model:
        traj.latents = model.encode(traj.obs)
        traj.next_latents = model.encode(traj.next_obs)
    return traj


@dataclass
class PCA:
    """Principal axes of a latent cloud; `project(y)` maps new latents the same way."""

    coords: np.ndarray  # [T, n]
    components: np.ndarray  # [n, L] (rows: unit principal axes)
    mean: np.ndarray  # [L]
    explained_variance_ratio: np.ndarray  # [n]

    def project(self, y: np.ndarray) -> np.ndarray:
        return (np.asarray(y, dtype=np.float64) - self.mean) @ self.components.T


def latent_pca(latents: np.ndarray, n: int = 3) -> PCA:
    """PCA by SVD of the centred latents [T, L]; n is capped at min(T, L). Component signs are
    fixed (largest |entry| positive) so repeated runs give the same picture."""
    y = np.asarray(latents, dtype=np.float64)
    mean = y.mean(0)
    _, s, vt = np.linalg.svd(y - mean, full_matrices=False)
    n = min(n, vt.shape[0])
    comps = vt[:n]
    signs = np.sign(comps[np.arange(n), np.abs(comps).argmax(1)])
    comps = comps * np.where(signs == 0, 1.0, signs)[:, None]
    var = s ** 2
    ratio = var[:n] / var.sum() if var.sum() > 0 else np.zeros(n)
    return PCA(coords=(y - mean) @ comps.T, components=comps, mean=mean, explained_variance_ratio=ratio)

