"""Environments for S independent trials, stepped together.

CleanRL wraps each env as FlattenObservation -> RecordEpisodeStatistics -> ClipAction ->
NormalizeObservation -> clip obs [-10, 10] -> NormalizeReward(gamma) -> clip reward [-10, 10].
Those wrappers update their running statistics in numpy one env and one step at a time, which
costs as much as the physics. Here the raw envs (gym.make + FlattenObservation) are stepped one
per trial and the statistics of all trials live in [S, ...] arrays updated in one vectorised op,
with the same arithmetic as gymnasium's RunningMeanStd (tested against the wrappers).

Autoreset is same-step: when an episode ends, the step returns the real final observation
separately (`final_obs`) and the next episode's reset observation as `obs`, so no transition
pairs a terminal observation with a reset one and no fake zero-reward step enters a rollout.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Optional

import gymnasium as gym
import mujoco
import numpy as np

from kippo.envs import linear as linear_env
from kippo.errors import EnvError, first_line

linear_env.register()

OBS_CLIP = 10.0
REWARD_CLIP = 10.0
NORM_EPS = 1e-8  # gymnasium NormalizeObservation / NormalizeReward epsilon


def env_module(env_id: str) -> Optional[str]:
    """The Python module an id names before a ':' (`mod:Env-v0`), which gym.make imports, i.e.
    runs; None for a plain id."""
    return env_id.split(":", 1)[0] if isinstance(env_id, str) and ":" in env_id else None


def check_env_id(env_id: str, env_kwargs: Optional[dict] = None) -> gym.Env:
    """Make the env once to check it exists and has a Box action space; returns it (caller closes).
    An id `mod:Env-v0` imports `mod`: kippo passes such ids here only when the user typed them
    (or allowed the module by name for an id read from a checkpoint, kippo.checkpoint.load)."""

    if not isinstance(env_id, str) or env_id.count(":") > 1:
        raise EnvError(f"{env_id!r} is not a gymnasium environment id (use Name-vN, namespace/Name-vN "
                       "or module:Name-vN), e.g. InvertedPendulum-v4")
    mod = env_module(env_id)
    try:
        env = gym.make(env_id, **(env_kwargs or {}))
    except gym.error.Error as e:  # NameNotFound, VersionNotFound, DependencyNotInstalled, ...
        raise EnvError(f"unknown or unavailable environment {env_id!r}: {first_line(e)}. "
                       "Use a registered gymnasium id such as InvertedPendulum-v4, Hopper-v4 or "
                       "LunarLanderContinuous-v3.") from None
    except ImportError as e:  # ModuleNotFoundError: the `mod:` part of the id
        raise EnvError(f"environment {env_id!r}: cannot import the module {mod!r} it names "
                       f"({first_line(e).split('. Environment registration')[0]}); install it, or use a "
                       "registered id such as InvertedPendulum-v4") from None
    except (TypeError, ValueError, AttributeError) as e:  # bad kwargs, a malformed id
        raise EnvError(f"cannot make environment {env_id!r} with kwargs {env_kwargs or {}!r} "
                       f"({type(e).__name__}: {first_line(e)}); use a registered id and its own arguments") from None
    if not isinstance(env.action_space, gym.spaces.Box):
        env.close()
        raise EnvError(f"{env_id!r} has a {type(env.action_space).__name__} action space; kippo trains "
                       "continuous-control agents and needs a Box action space (e.g. Pendulum-v1, "
                       "LunarLanderContinuous-v3).")
    if not isinstance(env.observation_space, (gym.spaces.Box, gym.spaces.Dict, gym.spaces.Tuple)):
        env.close()
        raise EnvError(f"{env_id!r} has a {type(env.observation_space).__name__} observation space; "
                       "kippo needs a continuous (flattenable Box) observation.")
    return env


def make_raw_env(env_id: str, env_kwargs: Optional[dict] = None) -> gym.Env:
    return gym.wrappers.FlattenObservation(check_env_id(env_id, env_kwargs))


def control_dt(env: gym.Env) -> float:
    """The time between two agent steps: MuJoCo timestep x frame_skip; Box2D 1/FPS. An env that
    says neither gets 1.0 (time in steps) with a warning: dt only scales the continuous-time
    eigenvalues of the analysis, so it must not stop a training."""
    u = env.unwrapped
    if hasattr(u, "dt"):
        return float(u.dt)
    fps = u.metadata.get("render_fps")
    if fps:
        return 1.0 / float(fps)
    warnings.warn(f"{env.spec.id if env.spec else env} has no `dt` attribute and no metadata['render_fps']: "
                  "taking dt = 1.0, so continuous-time eigenvalues and frequencies are per step, not per "
                  "second (give the env a `dt` property to fix this)", stacklevel=2)
    return 1.0


class RunningMeanStd:
    """gymnasium.wrappers.utils.RunningMeanStd for S trials at once (mean/var [S, *shape]).

    dtype follows gymnasium: the wrapper's statistics start as float32 and numpy's promotion keeps
    them float32 for float32 observations (Box2D) and float64 for float64 ones (MuJoCo); the
    count is a float64 that enters the arithmetic in the statistics' dtype."""

    def __init__(self, num: int, shape: tuple = (), epsilon: float = 1e-4, dtype=np.float64):
        self.dtype = np.dtype(dtype)
        self.mean = np.zeros((num, *shape), dtype=self.dtype)
        self.var = np.ones((num, *shape), dtype=self.dtype)
        self.count = np.full(num, epsilon, dtype=np.float64)

    def update_single(self, x: np.ndarray, rows: Optional[np.ndarray] = None) -> None:
        """Update row s with one sample x[s] (batch of one: batch_var = 0), for the rows given."""
        rows = slice(None) if rows is None else rows
        mean, var, count = self.mean[rows], self.var[rows], self.count[rows]
        x = np.asarray(x, dtype=self.dtype)
        delta = x - mean
        tot = count + 1.0
        c = count.reshape(-1, *([1] * (mean.ndim - 1))).astype(self.dtype)
        t = tot.reshape(c.shape).astype(self.dtype)
        self.mean[rows] = mean + delta / t
        self.var[rows] = (var * c + np.square(delta) * c / t) / t
        self.count[rows] = tot

    def state(self) -> dict:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count.copy()}

    def load(self, st: dict) -> None:
        self.mean[...] = np.asarray(st["mean"], dtype=self.dtype)
        self.var[...] = np.asarray(st["var"], dtype=self.dtype)
        self.count[...] = np.asarray(st["count"], dtype=np.float64)


def normalize_obs(raw: np.ndarray, mean: np.ndarray, var: np.ndarray) -> np.ndarray:
    """NormalizeObservation then the [-10, 10] clip, in the wrappers' dtypes (float32 out)."""
    return np.clip(np.float32((raw - mean) / np.sqrt(var + NORM_EPS)), -OBS_CLIP, OBS_CLIP)


@dataclass
class StepResult:
    obs: np.ndarray  # [S, obs_dim] float32: normalised obs to act on next (reset obs after an end)
    reward: np.ndarray  # [S] float32: normalised, clipped reward
    terminated: np.ndarray  # [S] bool
    truncated: np.ndarray  # [S] bool
    final_obs: np.ndarray  # [S, obs_dim] float32: the real next obs of this transition (normalised)
    applied: np.ndarray  # [S, act_dim] float32: the actions the envs executed (clipped to the bounds)
    raw_final_obs: np.ndarray  # [S, obs_dim]: the same, raw (the env's dtype, at least float32)
    episodes: list  # (trial, raw return, length) for each episode that ended this step

    @property
    def done(self) -> np.ndarray:
        return np.logical_or(self.terminated, self.truncated)


class TrialEnvs:
    """One env per trial, CleanRL's wrapper semantics with vectorised statistics."""

    def __init__(self, env_id: str, num: int, gamma: float, env_kwargs: Optional[dict] = None,
                 update_stats: bool = True):
        self.env_id = env_id
        self.env_kwargs = dict(env_kwargs or {})
        self.envs = [make_raw_env(env_id, self.env_kwargs) for _ in range(num)]
        self.num = num
        self.gamma = gamma
        self.update_stats = update_stats
        space = self.envs[0].observation_space
        self.obs_dim = int(np.prod(space.shape))
        self.obs_dtype = np.result_type(space.dtype, np.float32)  # raw observations, their statistics
        aspace = self.envs[0].action_space
        self.act_dim = int(np.prod(aspace.shape))
        self.action_low = np.broadcast_to(aspace.low, (self.act_dim,)).astype(np.float32)
        self.action_high = np.broadcast_to(aspace.high, (self.act_dim,)).astype(np.float32)
        self.obs_rms = RunningMeanStd(num, (self.obs_dim,), dtype=self.obs_dtype)
        self.ret_rms = RunningMeanStd(num, ())
        self.discounted = np.zeros(num, dtype=np.float64)
        self.ep_return = np.zeros(num, dtype=np.float64)
        self.ep_length = np.zeros(num, dtype=np.int64)
        self.raw_obs = np.zeros((num, self.obs_dim), dtype=self.obs_dtype)

    # -- normalisation ---------------------------------------------------------------------
    def _norm(self, raw: np.ndarray, rows: Optional[np.ndarray] = None) -> np.ndarray:
        if self.update_stats:
            self.obs_rms.update_single(raw, rows)
        r = slice(None) if rows is None else rows
        return normalize_obs(raw, self.obs_rms.mean[r], self.obs_rms.var[r])

    def normalize(self, raw: np.ndarray) -> np.ndarray:
        """Normalise [S, obs_dim] raw observations with the current statistics (no update)."""
        return normalize_obs(raw, self.obs_rms.mean, self.obs_rms.var)

    # -- stepping --------------------------------------------------------------------------
    def reset(self, seeds: list[int]) -> np.ndarray:
        for s, env in enumerate(self.envs):
            o, _ = env.reset(seed=int(seeds[s]))
            env.action_space.seed(int(seeds[s]))
            self.raw_obs[s] = o
        self.ep_return[:] = 0
        self.ep_length[:] = 0
        return self._norm(self.raw_obs)

    def step(self, actions: np.ndarray) -> StepResult:
        """actions [S, act_dim] (unclipped policy samples; clipped here as ClipAction does)."""
        actions = np.clip(actions, self.action_low, self.action_high)
        S = self.num
        raw_next = np.empty((S, self.obs_dim), dtype=self.obs_dtype)
        reward = np.empty(S, dtype=np.float64)
        term = np.zeros(S, dtype=bool)
        trunc = np.zeros(S, dtype=bool)
        for s, env in enumerate(self.envs):
            o, r, te, tr, _ = env.step(actions[s])
            raw_next[s], reward[s], term[s], trunc[s] = o, r, te, tr
        self.ep_return += reward
        self.ep_length += 1
        final = self._norm(raw_next)
        # NormalizeReward: discounted return estimate (reset on termination only, as gymnasium 1.x)
        self.discounted = self.discounted * self.gamma * (1 - term) + reward
        if self.update_stats:
            self.ret_rms.update_single(self.discounted)
        rew = np.clip(reward / np.sqrt(self.ret_rms.var + NORM_EPS), -REWARD_CLIP, REWARD_CLIP)
        done = term | trunc
        episodes = []
        self.raw_obs = raw_next
        obs = final
        if done.any():
            obs = final.copy()
            self.raw_obs = raw_next.copy()
            rows = np.flatnonzero(done)
            for s in rows:
                episodes.append((int(s), float(self.ep_return[s]), int(self.ep_length[s])))
                o, _ = self.envs[s].reset()
                self.raw_obs[s] = o
            self.ep_return[rows] = 0
            self.ep_length[rows] = 0
            obs[rows] = self._norm(self.raw_obs[rows], rows)
        return StepResult(obs, rew.astype(np.float32), term, trunc, final, actions, raw_next, episodes)

    # -- snapshots (checkpoint / resume): one pair, the checkpoint's keys both ways ---------------
    def norm_state(self, s: int) -> dict:
        """Trial s's normalisation statistics as the checkpoint stores them (obs_norm, reward_norm)."""
        return {
            "obs_norm": {"mean": self.obs_rms.mean[s].copy(), "var": self.obs_rms.var[s].copy(),
                         "count": float(self.obs_rms.count[s]), "epsilon": NORM_EPS, "clip": OBS_CLIP},
            "reward_norm": {"mean": float(self.ret_rms.mean[s]), "var": float(self.ret_rms.var[s]),
                            "count": float(self.ret_rms.count[s]), "discounted_return": float(self.discounted[s]),
                            "epsilon": NORM_EPS, "clip": REWARD_CLIP, "gamma": self.gamma},
        }

    def load_norm_state(self, s: int, st: dict) -> None:
        """The inverse of `norm_state` (arrays may come back as tensors)."""
        on, rn = st["obs_norm"], st["reward_norm"]
        self.obs_rms.mean[s] = np.asarray(on["mean"], dtype=self.obs_rms.dtype)
        self.obs_rms.var[s] = np.asarray(on["var"], dtype=self.obs_rms.dtype)
        self.obs_rms.count[s] = float(on["count"])
        self.ret_rms.mean[s] = float(rn["mean"])
        self.ret_rms.var[s] = float(rn["var"])
        self.ret_rms.count[s] = float(rn["count"])
        self.discounted[s] = float(rn["discounted_return"])

    def env_state(self, s: int) -> Optional[dict]:
        """An exact snapshot of trial s's env mid-episode, or None where the simulator has none
        (Box2D): such an env starts a fresh episode on resume."""
        st = snapshot_env(self.envs[s])
        if st is None:
            return None
        st.update(raw_obs=self.raw_obs[s].copy(), ep_return=float(self.ep_return[s]),
                  ep_length=int(self.ep_length[s]))
        return st

    def load_env_state(self, s: int, st: Optional[dict], reseed: int) -> None:
        if st is None:
            o, _ = self.envs[s].reset(seed=int(reseed))
            self.raw_obs[s] = o
            self.ep_return[s] = 0
            self.ep_length[s] = 0
            return
        restore_env(self.envs[s], st)
        self.raw_obs[s] = st["raw_obs"]
        self.ep_return[s] = st["ep_return"]
        self.ep_length[s] = st["ep_length"]

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _time_limit(env: gym.Env) -> Optional[gym.wrappers.TimeLimit]:
    e = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, gym.wrappers.TimeLimit):
            return e
        e = e.env
    return None


def _rng_state(u) -> dict:
    return u.np_random.bit_generator.state


def snapshot_env(env: gym.Env) -> Optional[dict]:
    u = env.unwrapped
    tl = _time_limit(env)
    base = {"elapsed_steps": int(tl._elapsed_steps) if tl is not None and tl._elapsed_steps is not None else 0,
            "np_random": _rng_state(u)}
    if hasattr(u, "model") and hasattr(u, "data") and type(u.model).__module__.startswith("mujoco"):
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        buf = np.empty(mujoco.mj_stateSize(u.model, spec), dtype=np.float64)
        mujoco.mj_getState(u.model, u.data, buf, spec)
        base["mujoco_state"] = buf
        return base
    if hasattr(u, "get_state") and hasattr(u, "set_state") and isinstance(u, linear_env.LinearSystemEnv):
        base["linear_state"] = u.get_state()
        return base
    return None


def restore_env(env: gym.Env, st: dict) -> None:
    u = env.unwrapped
    tl = _time_limit(env)
    if tl is not None:
        tl._elapsed_steps = int(st["elapsed_steps"])
    u.np_random.bit_generator.state = st["np_random"]
    if "mujoco_state" in st:
        mujoco.mj_setState(u.model, u.data, np.asarray(st["mujoco_state"], dtype=np.float64),
                           mujoco.mjtState.mjSTATE_INTEGRATION)
    elif "linear_state" in st:
        u.set_state(st["linear_state"])
