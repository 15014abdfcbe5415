"""A trained agent outside kippo, with SB3's habits: `kippo.load_policy(name_or_path)` returns a
FrozenPolicy whose `predict(obs, deterministic=True)` maps raw observations (one [d] or a batch
[N, d], numpy) to actions in the env's action box, as `action, _ = model.predict(obs)` does in
Stable-Baselines3.

What it computes is what the agent was trained to see: the checkpoint's observation statistics,
frozen (normalise, clip to [-10, 10]), then the state encoder (KIPPO), then the actor's mean;
nothing of the decoder, action encoder, K, B or critic. The forward pass is kippo's numpy one
(kippo.algo.inference, the rollout's), with the weights copied once at load. The ONNX export
(kippo.agent.onnx_export) is the same graph, written out.
"""

from __future__ import annotations

import numpy as np

from kippo import checkpoint as ckpt_mod
from kippo.algo.inference import mlp_forward, mlp_weights
from kippo.envs import normalize_obs


class FrozenPolicy:
    """A checkpoint's deterministic (or sampled) policy on raw observations, statistics frozen."""

    def __init__(self, ckpt: dict, seed: int = 0):
        ac, km = ckpt_mod.build_models(ckpt)
        env = ckpt["env"]
        self.env_id: str = env["id"]
        self.algo: str = ckpt["algo"]
        self.obs_dim, self.act_dim = int(env["obs_dim"]), int(env["act_dim"])
        self.action_low = np.asarray(env["action_low"], dtype=np.float32)  # [A]
        self.action_high = np.asarray(env["action_high"], dtype=np.float32)  # [A]
        self.obs_mean = ckpt["obs_norm"]["mean"].numpy().copy()  # [d], the dtype the wrappers used
        self.obs_var = ckpt["obs_norm"]["var"].numpy().copy()  # [d]
        self.encoder = mlp_weights(km.encoder) if km is not None else None
        self.actor = mlp_weights(ac.actor_mean)
        self.std = np.exp(ac.actor_logstd.detach().numpy()[0, 0])  # [A]
        self.rng = np.random.default_rng(seed)

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Raw observations [N, d] -> what the networks see [N, d] float32."""
        return normalize_obs(obs, self.obs_mean, self.obs_var)

    def mean_action(self, x: np.ndarray) -> np.ndarray:
        """Normalised observations [N, d] -> the actor's mean [N, A], not yet clipped."""
        h = x[None].astype(np.float32)  # [1, N, d]: the networks' trial dimension S = 1
        if self.encoder is not None:
            h = mlp_forward(self.encoder, h)  # [1, N, latent]
        return mlp_forward(self.actor, h)[0]  # [N, A]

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
        check_finite(batch, single)
        a = self.mean_action(self.normalize(batch))
        if not deterministic:
            a = a + self.std * self.rng.standard_normal(a.shape).astype(np.float32)
        a = np.clip(a, self.action_low, self.action_high)
        return (a[0] if single else a), None

    def __repr__(self) -> str:
        return f"FrozenPolicy({self.env_id}, {self.algo}, obs {self.obs_dim} -> action {self.act_dim})"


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


def load_policy(name_or_path: str, seed: int = 0, allow_env_module: tuple[str, ...] = ()) -> FrozenPolicy:
    """The policy of a checkpoint, run directory, export or `zoo:ENV[/ALGO]` name (kippo's
    checked loader: weights only, env ids vetted). `seed` seeds the noise of
    predict(deterministic=False)."""
    return FrozenPolicy(ckpt_mod.load(name_or_path, allow_env_module=allow_env_module), seed=seed)
