"""Roll out the saved policy and keep everything later analyses and the viewer need, in one
flat, episode-tagged table that saves to one .npz.

Rows are transitions t of all episodes concatenated: obs[t] -> action[t] -> next_obs[t]. The last
row of an episode has the real final observation as next_obs (never a reset observation), so
prediction windows built with `done` as the boundary never cross episodes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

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


def collect(model: LoadedModel, episodes: int = 10, seed: int = 0, deterministic: bool = True,
            max_steps: Optional[int] = None, progress: bool = True) -> Trajectories:
    """Run the saved policy for `episodes` episodes; episode i resets with seed + i, and sampled
    actions (deterministic=False) draw from a generator seeded with `seed`, so a rollout is
    reproducible. `max_steps` caps an episode (it is then marked truncated)."""
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: collect at least one episode")
    policy = model.policy(deterministic=deterministic, seed=seed)
    env = model.make_env()
    mj = _mujoco_data(env)
    cols: dict[str, list] = {k: [] for k in ("obs_raw", "next_obs_raw", "actions", "policy_actions", "rewards",
                                            "terminated", "truncated", "episode", "step", "qpos", "qvel")}
    from rich.progress import Progress

    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(f"rollout {model.env_id}", total=episodes)
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            t, done = 0, False
            while not done:
                if mj is not None:
                    cols["qpos"].append(np.array(mj.qpos, dtype=np.float64))
                    cols["qvel"].append(np.array(mj.qvel, dtype=np.float64))
                a_pol = policy(obs)
                a = policy.clip(a_pol)
                nxt, r, term, trunc, _ = env.step(a)
                t += 1
                if max_steps is not None and t >= max_steps and not term:
                    trunc = True
                for k, v in (("obs_raw", obs), ("next_obs_raw", nxt), ("actions", a), ("policy_actions", a_pol),
                             ("rewards", float(r)), ("terminated", bool(term)), ("truncated", bool(trunc)),
                             ("episode", i), ("step", t - 1)):
                    cols[k].append(v)
                obs, done = nxt, bool(term or trunc)
            bar.advance(task)
    env.close()
    obs_raw = np.asarray(cols["obs_raw"], dtype=np.float64)
    next_raw = np.asarray(cols["next_obs_raw"], dtype=np.float64)
    term, trunc = np.asarray(cols["terminated"]), np.asarray(cols["truncated"])
    traj = Trajectories(
        obs_raw=obs_raw, obs=model.normalize(obs_raw), next_obs_raw=next_raw, next_obs=model.normalize(next_raw),
        actions=np.asarray(cols["actions"], dtype=np.float32),
        policy_actions=np.asarray(cols["policy_actions"], dtype=np.float32),
        rewards=np.asarray(cols["rewards"], dtype=np.float64), terminated=term, truncated=trunc, done=term | trunc,
        episode=np.asarray(cols["episode"], dtype=np.int64), step=np.asarray(cols["step"], dtype=np.int64),
        qpos=np.asarray(cols["qpos"]) if mj is not None else None,
        qvel=np.asarray(cols["qvel"]) if mj is not None else None,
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

