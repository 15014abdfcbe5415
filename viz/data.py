"""What the viewer shows, obtained through koopman_tools (the one place viz touches it).

viz never trains and never re-implements an analysis koopman_tools provides: loading, rollouts,
latent PCA, spectrum, prediction error and baselines all come from there. This module only
slices the flat trajectory table into episodes and turns model outputs into plot-ready arrays.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional

import numpy as np

from kippo.errors import first_line
from koopman_tools import trajectories as kt_traj
from koopman_tools.loading import load
from koopman_tools.predictors import LEARNED
from koopman_tools.predictors import make_predictor as kt_make


class ViewError(ValueError):
    """Input the viewer cannot show (missing file, mismatched trajectories, ...)."""


def load_model(path: str, allow_env_module=()):
    """koopman_tools' LoadedModel; raises kippo.checkpoint.CheckpointError for bad paths, bad
    checkpoints and env ids naming a module not in `allow_env_module`."""
    return load(path, allow_env_module=allow_env_module)


def get_trajectories(model, episodes: int, seed: int, trajectories_file: Optional[str] = None,
                     deterministic: bool = True):
    if trajectories_file is not None:
        if not os.path.isfile(trajectories_file):
            raise ViewError(f"--trajectories {trajectories_file!r}: no such file (save one with "
                            "koopman_tools.trajectories.collect(...).save(path))")
        try:
            traj = kt_traj.Trajectories.load(trajectories_file)
        except Exception as e:  # zip/npz errors, missing arrays
            raise ViewError(f"--trajectories {trajectories_file!r} is not a saved Trajectories file "
                            f"({type(e).__name__}: {first_line(e, 150)}); save one with "
                            "koopman_tools.trajectories.collect(...).save(path), or leave the option out") from None
        if traj.obs.shape[1] != model.obs_dim or traj.actions.shape[1] != model.act_dim:
            raise ViewError(f"--trajectories {trajectories_file!r} has obs/action dims "
                            f"{traj.obs.shape[1]}/{traj.actions.shape[1]}; the checkpoint ({model.env_id}) has "
                            f"{model.obs_dim}/{model.act_dim}")
        env_id = (traj.meta or {}).get("env_id")
        if env_id and env_id != model.env_id:
            raise ViewError(f"--trajectories {trajectories_file!r} was collected on {env_id}, "
                            f"the checkpoint is for {model.env_id}")
        if model.has_latent_model and traj.latents is None:
            traj.latents = model.encode(traj.obs)
            traj.next_latents = model.encode(traj.next_obs)
        return traj
    if episodes < 1:
        raise ViewError(f"--episodes {episodes}: show at least one episode")
    return kt_traj.collect(model, episodes=episodes, seed=seed, deterministic=deterministic, progress=False)


@dataclass
class Episode:
    """One episode's rows of the trajectory table (T steps): states obs[0..T-1] before each
    action and states[1..T] after it (states = obs plus the final next_obs, T + 1 rows)."""

    index: int
    seed: Optional[int]
    obs_raw: np.ndarray  # [T, d]
    states_raw: np.ndarray  # [T + 1, d]
    states: np.ndarray  # [T + 1, d] normalised
    actions: np.ndarray  # [T, A] applied (clipped): what the env executed, what every predictor is fed
    rewards: np.ndarray  # [T]
    latents: Optional[np.ndarray]  # [T + 1, L]
    qpos: Optional[np.ndarray]  # [T, nq]
    qvel: Optional[np.ndarray]
    driver: str = ""  # who acted, where the trajectories say (a controller's replay: "policy", "MPC N=20 on ...")

    @property
    def length(self) -> int:
        return len(self.rewards)


def split_episodes(traj) -> list[Episode]:
    """The trajectory table per episode. Its meta may name each episode's seed and driver
    (`episode_seeds`, `episode_labels`: koopman_tools.mpc.replay_trajectories' controllers beside
    the policy); else episode e has seed meta["seed"] + e."""
    meta = traj.meta or {}
    seed0 = meta.get("seed")
    seeds, drivers = meta.get("episode_seeds"), meta.get("episode_labels")
    out = []
    for e in range(traj.n_episodes):
        r = np.flatnonzero(traj.episode == e)
        r = r[np.argsort(traj.step[r], kind="stable")]
        last = r[-1:]
        lat = None
        if traj.latents is not None:
            nl = traj.next_latents if traj.next_latents is not None else traj.latents
            lat = np.concatenate([traj.latents[r], nl[last]])
        out.append(Episode(
            index=e, seed=int(seeds[e]) if seeds else (None if seed0 is None else int(seed0) + e),
            driver=str(drivers[e]) if drivers else "",
            obs_raw=traj.obs_raw[r],
            states_raw=np.concatenate([traj.obs_raw[r], traj.next_obs_raw[last]]),
            states=np.concatenate([traj.obs[r], traj.next_obs[last]]).astype(np.float64),
            actions=traj.actions[r], rewards=traj.rewards[r], latents=lat,
            qpos=None if traj.qpos is None else traj.qpos[r], qvel=None if traj.qvel is None else traj.qvel[r]))
    return [ep for ep in out if ep.length > 0]


@dataclass
class Prediction:
    """A predictor's open-loop prediction from step t of an episode, with what really happened."""

    t: int
    steps: np.ndarray  # [H + 1] t .. t + H
    pred_raw: np.ndarray  # [H + 1, d]: the start (decode(encode(x_t)) for the learned model), then x_hat_1..H
    true_raw: np.ndarray  # [H + 1, d]
    pred_norm: np.ndarray  # [H + 1, d]
    true_norm: np.ndarray
    latents: Optional[np.ndarray]  # [H + 1, L]: y_t, y_hat_1..H (learned model only)

    @property
    def step_errors(self) -> np.ndarray:
        """e(k) of this one window, k = 1..H: mean over dimensions of |x_hat_k - x_k| in normalised
        units, the per-window error koopman_tools.prediction averages into e(k)."""
        return np.abs(self.pred_norm[1:] - self.true_norm[1:]).mean(-1)


def make_predictor(model, name: str = LEARNED):
    """koopman_tools' predictor by name (the registry `kippo inspect` scores); the learned one
    needs no fit, baselines are fitted by the caller (koopman_tools.fit_predictors)."""
    return kt_make(name, model)


def predict_from(predictor, model, ep: Episode, t: int, horizon: int) -> Optional[Prediction]:
    """`predictor` (koopman_tools' protocol) from step t with the episode's applied actions, the
    same input `kippo inspect` scores it with, clipped to the episode's end; None at the last
    state or without a predictor."""
    if predictor is None:
        return None
    H = min(int(horizon), ep.length - t)
    if H < 1:
        return None
    x0 = ep.states[t:t + 1]
    y_hat, x_hat = predictor.predict_with_latents(x0, ep.actions[None, t:t + H])  # [1, H, L] or None, [1, H, d]
    latents = np.concatenate([predictor.encode(x0), y_hat[0]]) if predictor.has_latents else None
    pred_norm = np.concatenate([predictor.start(x0), x_hat[0]])
    true_norm = ep.states[t:t + H + 1]
    return Prediction(t=t, steps=np.arange(t, t + H + 1), pred_raw=model.denormalize(pred_norm),
                      true_raw=ep.states_raw[t:t + H + 1], pred_norm=pred_norm, true_norm=true_norm, latents=latents)


def latent_pca(latents: np.ndarray, n: int = 3):
    """koopman_tools' PCA of the latents (has .coords and .project(y))."""
    return kt_traj.latent_pca(latents, n=n)
