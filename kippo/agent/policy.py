"""A trained agent outside kippo, with SB3's habits: `kippo.load_policy(name_or_path)` returns a
FrozenPolicy whose `predict(obs, deterministic=True)` maps raw observations (one [d] or a batch
[N, d], numpy) to actions in the env's action box, as `action, _ = model.predict(obs)` does in
Stable-Baselines3.

What it computes is what the agent was trained to see: the checkpoint's observation statistics,
frozen (normalise, clip to [-10, 10]), then the state encoder (KIPPO), then the actor's mean;
nothing of the decoder, action encoder, K, B or critic. The forward pass is kippo's numpy one
(kippo.algo.inference, the rollout's), with the weights copied once at load, or torch's (the
backend kippo eval, kippo inspect and the robustness audit use). The ONNX export
(kippo.agent.onnx_export) is the same graph, written out.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch

from kippo import checkpoint as ckpt_mod
from kippo.algo.inference import mlp_forward, mlp_weights
from kippo.envs import normalize_obs


class FrozenPolicy:
    """A checkpoint's policy on raw observations, statistics frozen: the one way from a checkpoint
    to an action (kippo eval, kippo.load_policy, kippo inspect's rollouts, the robustness audit).

    backend "numpy" (load_policy's default): kippo.algo.inference's forward over a batch [1, N, d],
    weights copied once; light and fast per call. backend "torch": the networks built with S =
    `episodes` copies of the checkpoint's trial, row i of a call in trial slice i ([n, 1, d]), so
    each row is computed exactly as a lone observation is (the trainer's S-invariant arithmetic):
    eval's episodes, the audit's side-by-side episodes and the robustness audit's sigma = 0 row are
    then the same numbers bit for bit. Sampled actions add exp(logstd) * N(0, 1), drawn from the
    backend's generator (seeded with `seed`)."""

    def __init__(self, ckpt: dict, backend: str = "numpy", device: str = "cpu", episodes: int = 1, seed: int = 0):
        if backend not in ("numpy", "torch"):
            raise ValueError(f"backend={backend!r}: choose numpy or torch")
        env = ckpt["env"]
        self.ckpt, self.backend, self.device, self.episodes = ckpt, backend, device, int(episodes)
        self.env_id: str = env["id"]
        self.algo: str = ckpt["algo"]
        self.obs_dim, self.act_dim = int(env["obs_dim"]), int(env["act_dim"])
        self.action_low = np.asarray(env["action_low"], dtype=np.float32)  # [A]
        self.action_high = np.asarray(env["action_high"], dtype=np.float32)  # [A]
        self.obs_mean = ckpt["obs_norm"]["mean"].numpy().copy()  # [d], the dtype the wrappers used
        self.obs_var = ckpt["obs_norm"]["var"].numpy().copy()  # [d]
        if backend == "torch":
            self.ac, self.km = ckpt_mod.build_models(ckpt, device, trials=self.episodes)
            self.gen = torch.Generator().manual_seed(seed)
        else:
            ac, km = ckpt_mod.build_models(ckpt)
            self.encoder = mlp_weights(km.encoder) if km is not None else None
            self.actor = mlp_weights(ac.actor_mean)
            self.std = np.exp(ac.actor_logstd.detach().numpy()[0, 0])  # [A]
            self.rng = np.random.default_rng(seed)

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Raw observations [..., d] -> what the networks see, float32 (the wrappers' arithmetic)."""
        return normalize_obs(np.asarray(obs, dtype=self.obs_mean.dtype), self.obs_mean, self.obs_var)

    def mean_action(self, x: np.ndarray, rows: Optional[Sequence[int]] = None) -> np.ndarray:
        """Normalised observations [m, d] -> the actor's mean [m, A], not yet clipped. torch: row j
        goes to trial slice rows[j] (default j); the other slices idle on zeros."""
        if self.backend == "numpy":
            h = np.asarray(x, dtype=np.float32)[None]  # [1, m, d]: the networks' trial dimension S = 1
            if self.encoder is not None:
                h = mlp_forward(self.encoder, h)  # [1, m, latent]
            return mlp_forward(self.actor, h)[0]  # [m, A]
        rows = list(range(len(x))) if rows is None else list(rows)
        full = np.zeros((self.episodes, self.obs_dim), dtype=np.float32)
        full[rows] = x
        with torch.no_grad():
            h = torch.from_numpy(full).to(self.device).view(self.episodes, 1, -1)  # [n, 1, d]: slice i, row i
            h = self.km.encode(h) if self.km is not None else h
            return self.ac.dist_params(h)[0].view(self.episodes, -1).cpu().numpy()[rows]

    def noise(self, m: int) -> np.ndarray:
        """exp(logstd) * N(0, 1) for m rows [m, A], from this policy's generator."""
        if self.backend == "numpy":
            return self.std * self.rng.standard_normal((m, self.act_dim)).astype(np.float32)
        with torch.no_grad():
            z = torch.randn((m, self.act_dim), generator=self.gen).to(self.device)
            return (self.ac.actor_logstd[0, 0].exp() * z).cpu().numpy()

    def act(self, raw_obs: np.ndarray, rows: Optional[Sequence[int]] = None, deterministic: bool = True) -> np.ndarray:
        """Raw observations [m, d] -> unclipped actions [m, A] (the env's ClipAction clips later)."""
        a = self.mean_action(self.normalize(raw_obs), rows)
        return a if deterministic else a + self.noise(len(a))

    def __call__(self, raw_obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """One raw observation [d] -> its unclipped action [A] (kippo eval's step)."""
        return self.act(np.asarray(raw_obs).reshape(1, -1), deterministic=deterministic)[0]

    def clip(self, a: np.ndarray) -> np.ndarray:
        """Actions into the action box, as the env's ClipAction applied them in training."""
        return np.clip(np.asarray(a, dtype=np.float32), self.action_low, self.action_high)

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        """(actions, None) for one observation [d] (-> [A]) or a batch [N, d] (-> [N, A]).

        Actions are clipped to the action box, as the env's ClipAction applied them in training
        (SB3's predict clips too). `state` and `episode_start` are SB3's recurrent arguments,
        accepted and ignored (the policy has no memory); the None returned is that state."""
        obs = np.asarray(obs)
        single = obs.ndim == 1
        batch = obs.reshape(1, -1) if single else obs
        if batch.ndim != 2 or batch.shape[1] != self.obs_dim:
            raise ValueError(f"observation of shape {tuple(obs.shape)}: this policy ({self.env_id}) takes "
                             f"[{self.obs_dim}] or [N, {self.obs_dim}]; flatten dict/image observations first")
        if self.backend == "torch" and len(batch) > self.episodes:
            raise ValueError(f"{len(batch)} observations: this torch policy was built for {self.episodes} at once "
                             "(FrozenPolicy(..., episodes=N)); the numpy backend takes any batch")
        check_finite(batch, single)
        a = self.clip(self.act(batch, deterministic=deterministic))
        return (a[0] if single else a), None

    def __repr__(self) -> str:
        return f"FrozenPolicy({self.env_id}, {self.algo}, obs {self.obs_dim} -> action {self.act_dim}, {self.backend})"


def check_finite(batch: np.ndarray, single: bool) -> None:
    """ValueError naming the entries of observations [N, d] that are NaN or infinite: the networks
    would turn them into NaN actions (or, for an infinity, the clip's bound), and a controller fed
    those does something undefined. A deployment API says so instead of passing them on."""
    bad = ~np.isfinite(batch)
    if not bad.any():
        return
    where = lambda cols: ", ".join(map(str, np.flatnonzero(cols)[:10])) + (", ..." if cols.sum() > 10 else "")
    if single:
        raise ValueError(f"the observation is not finite at entries [{where(bad[0])}] (NaN or inf): check the "
                         "sensor or the env that produced it; a policy acts on finite numbers only")
    rows = np.flatnonzero(bad.any(1))
    told = "; ".join(f"row {r}: entries [{where(bad[r])}]" for r in rows[:5]) + ("; ..." if len(rows) > 5 else "")
    raise ValueError(f"{len(rows)} of {len(batch)} observations are not finite (NaN or inf): {told}; drop or "
                     "repair those rows first; a policy acts on finite numbers only")


def load_policy(name_or_path: str, seed: int = 0, allow_env_module: tuple[str, ...] = (),
                backend: str = "numpy") -> FrozenPolicy:
    """The policy of a checkpoint, run directory, export or `zoo:ENV[/ALGO]` name (kippo's
    checked loader: weights only, env ids vetted). `seed` seeds the noise of
    predict(deterministic=False); backend "torch" computes as kippo eval does."""
    return FrozenPolicy(ckpt_mod.load(name_or_path, allow_env_module=allow_env_module), backend=backend, seed=seed)
