"""Load a kippo checkpoint (file or run directory) once, into the one object every analysis takes.

The checkpoint format is defined in kippo.checkpoint; this module only wraps it: torch nets in
eval mode, K and B as float64 numpy, the saved (frozen) observation statistics, an env factory,
and numpy helpers for the latent model so analyses never touch the [S, N, F] trial dimension.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from kippo import checkpoint as ckpt_mod
from kippo.agent.policy import FrozenPolicy
from kippo.errors import CheckpointError  # noqa: F401 - re-exported (koopman_tools.loading.CheckpointError)


class NoLatentModelError(ValueError):
    """The checkpoint has no latent model (a PPO/RPO baseline), so K/B analyses cannot run."""


def load_checkpoint(path: str, device: str = "cpu", allow_env_module=()) -> dict:
    """kippo.checkpoint.load: weights_only=True, the one completeness check every reader gets,
    env ids that would import a module refused unless allowed by name; a clear CheckpointError."""
    return ckpt_mod.load(path, map_location=device, allow_env_module=allow_env_module)


@dataclass
class LoadedModel:
    """One trial of a kippo run, ready for analysis. Build it with `load(path)`."""

    ckpt: dict
    path: str
    device: str
    actor_critic: torch.nn.Module
    koopman: Optional[torch.nn.Module]
    K: Optional[np.ndarray]
    B: Optional[np.ndarray]

    # ---- facts from the checkpoint --------------------------------------------------------
    @property
    def config(self) -> dict:
        return dict(self.ckpt["config"])

    @property
    def algo(self) -> str:
        return str(self.ckpt["algo"])

    @property
    def env_id(self) -> str:
        return str(self.ckpt["env"]["id"])

    @property
    def env_kwargs(self) -> dict:
        return dict(self.ckpt["env"].get("kwargs") or {})

    @property
    def dt(self) -> float:
        return float(self.ckpt["env"]["dt"])

    @property
    def obs_dim(self) -> int:
        return int(self.ckpt["env"]["obs_dim"])

    @property
    def act_dim(self) -> int:
        return int(self.ckpt["env"]["act_dim"])

    @property
    def action_low(self) -> np.ndarray:
        return np.asarray(self.ckpt["env"]["action_low"], dtype=np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return np.asarray(self.ckpt["env"]["action_high"], dtype=np.float32)

    @property
    def has_latent_model(self) -> bool:
        return self.koopman is not None

    @property
    def latent_dim(self) -> Optional[int]:
        return None if self.K is None else int(self.K.shape[0])

    @property
    def latent_action_dim(self) -> Optional[int]:
        return None if self.B is None else int(self.B.shape[1])

    @property
    def name(self) -> str:
        return f"{self.env_id} / {self.algo} / seed {self.config.get('seed')} / step {self.ckpt.get('global_step')}"

    def require_latent_model(self, what: str) -> None:
        """Raise NoLatentModelError naming the analysis that needed K and B."""
        if not self.has_latent_model:
            raise NoLatentModelError(
                f"{self.path} is a {self.algo.upper()}-baseline checkpoint: it has no latent model (K, B); "
                f"{what} needs a KIPPO/KIRPO checkpoint. Trajectories, returns and the DMDc/EDMDc "
                "baselines still work on it.")

    # ---- environment and policy -----------------------------------------------------------
    def make_env(self, render_mode: Optional[str] = None):
        """A raw env (no normalisation wrappers): the statistics stay frozen because
        `normalize(raw)` applies the saved ones instead of updating running ones."""
        return ckpt_mod.make_env(self.ckpt, self.path, render_mode)

    def normalize(self, raw: np.ndarray) -> np.ndarray:
        """Raw observations [..., d] -> what the policy and the latent model see (float32)."""
        return ckpt_mod.normalize_observation(self.ckpt, raw)

    def denormalize(self, x_norm: np.ndarray) -> np.ndarray:
        """Normalised observations [..., d] -> raw units (float64; clipped values stay clipped)."""
        return ckpt_mod.denormalize_observation(self.ckpt, x_norm)

    def policy(self, episodes: int = 1, seed: int = 0) -> FrozenPolicy:
        """kippo.agent.policy.FrozenPolicy (torch): the saved policy on raw observations, as kippo
        eval computes it, for `episodes` episodes side by side (row i of a call in trial slice i:
        each episode's actions are those of the same episode alone); `act(raw [m, d], rows,
        deterministic)` -> unclipped actions, `clip(a)` the action box; sampled actions draw from
        a generator seeded with `seed`."""
        return FrozenPolicy(self.ckpt, "torch", self.device, episodes=episodes, seed=seed)

    def clip_action(self, u: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(u, dtype=np.float32), self.action_low, self.action_high)

    # ---- latent model as numpy (S = 1 handled here) ---------------------------------------
    def _run(self, fn, x: np.ndarray, what: str) -> np.ndarray:
        self.require_latent_model(what)
        t = torch.as_tensor(np.asarray(x, dtype=np.float32), device=self.device)
        with torch.no_grad():
            return fn(t.unsqueeze(0))[0].cpu().numpy().astype(np.float64)

    def encode(self, x_norm: np.ndarray) -> np.ndarray:
        """phi_x: normalised observations [N, d] -> latents [N, L]."""
        return self._run(self.koopman.encode if self.koopman else None, x_norm, "encode")

    def decode(self, y: np.ndarray) -> np.ndarray:
        """phi_x^-1: latents [N, L] -> normalised observations [N, d]."""
        return self._run(self.koopman.decode if self.koopman else None, y, "decode")

    def encode_action(self, u: np.ndarray) -> np.ndarray:
        """phi_u: actions [N, A] -> latent actions [N, L_u]."""
        return self._run(self.koopman.action_encoder if self.koopman else None, u, "encode_action")

    def predict(self, x0_norm: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Open-loop multi-step prediction with the learned model, as the trainer's CTE does it:
        y_0 = phi_x(x_0), y_k = K y_{k-1} + B phi_u(u_{k-1}), x_hat_k = phi_x^-1(y_k).
        x0_norm [N, d], actions [N, H, A] -> (y_hat [N, H, L], x_hat [N, H, d])."""
        self.require_latent_model("predict")
        x0 = torch.as_tensor(np.asarray(x0_norm, dtype=np.float32), device=self.device)
        a = torch.as_tensor(np.asarray(actions, dtype=np.float32), device=self.device)
        N, H, _ = a.shape
        km = self.koopman
        with torch.no_grad():
            y_hat = km.predict_latent(km.encode(x0.unsqueeze(0)), a.unsqueeze(0))  # [1, N, H, L]
            x_hat = km.decode(y_hat.reshape(1, N * H, -1)).reshape(N, H, -1)
        return y_hat[0].cpu().numpy().astype(np.float64), x_hat.cpu().numpy().astype(np.float64)


def load(path: str, device: str = "cpu", allow_env_module=()) -> LoadedModel:
    """Load a checkpoint file or run directory; raises kippo.checkpoint.CheckpointError with a
    clear message when it is missing, corrupt, not a kippo checkpoint, incomplete, or names an env
    module (`mod:Env-v0`) not in `allow_env_module` (importing it would run its code)."""
    ckpt = load_checkpoint(path, device, allow_env_module)
    ac, km = ckpt_mod.build_models(ckpt, device)  # kippo.checkpoint.validate has checked that they fit
    K = B = None
    if km is not None:
        K = km.K[0].detach().cpu().numpy().astype(np.float64)
        B = km.B[0].detach().cpu().numpy().astype(np.float64)
    return LoadedModel(ckpt=ckpt, path=os.fspath(path), device=device, actor_critic=ac, koopman=km, K=K, B=B)
