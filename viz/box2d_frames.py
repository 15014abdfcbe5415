"""Rendered frames for envs without a simulator state to pose (Box2D: LunarLanderContinuous,
BipedalWalker): replay each episode's recorded actions from its reset seed in an env made with
render_mode="rgb_array", in a background thread, and keep the frames as JPEG bytes (a
600x400 frame is ~20 kB instead of 720 kB raw).

Box2D is deterministic, so the replay reproduces the recorded observations; each episode's
replay is checked against them and `mismatch[e]` says where it was not.
"""

from __future__ import annotations

import io
import threading
from typing import Callable, Optional, Sequence

import numpy as np
from PIL import Image


def encode_jpeg(rgb: np.ndarray, quality: int = 85) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def decode_jpeg(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def is_box2d(env) -> bool:
    return type(env.unwrapped).__module__.startswith("gymnasium.envs.box2d")


class FrameReplayer:
    """frames(e)[t]: the rgb frame of episode e at step t (state before action t; the last
    entry is the final state), rendered on a background thread, episode `first` first."""

    def __init__(self, make_env: Callable[..., object], seeds: Sequence[Optional[int]],
                 actions: Sequence[np.ndarray], obs: Sequence[np.ndarray], on_ready: Optional[Callable[[int], None]] = None,
                 first: int = 0):
        self.make_env = make_env
        self.seeds = list(seeds)
        self.actions = list(actions)
        self.obs = list(obs)
        self.on_ready = on_ready
        self._frames: dict[int, list[bytes]] = {}
        self.mismatch: dict[int, Optional[int]] = {}
        self.error: Optional[str] = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._order = [first] + [e for e in range(len(self.seeds)) if e != first]
        self._thread = threading.Thread(target=self._run, name="kippo-view-box2d-frames", daemon=True)
        self._thread.start()

    def ready(self, e: int) -> bool:
        with self._lock:
            return e in self._frames

    def frame(self, e: int, t: int) -> Optional[np.ndarray]:
        with self._lock:
            fr = self._frames.get(e)
        if fr is None:
            return None
        return decode_jpeg(fr[max(0, min(t, len(fr) - 1))])

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        try:
            env = self.make_env(render_mode="rgb_array")
        except Exception as e:  # pragma: no cover - env creation failed where collect succeeded
            self.error = f"cannot make a rendering env: {e}"
            return
        try:
            for e in self._order:
                if self._stop.is_set():
                    return
                frames, bad = self._replay(env, e)
                if frames is None:
                    return
                with self._lock:
                    self._frames[e] = frames
                    self.mismatch[e] = bad
                if self.on_ready is not None:
                    self.on_ready(e)
        finally:
            env.close()

    def _replay(self, env, e: int):
        seed = self.seeds[e]
        obs, _ = env.reset(seed=seed)
        bad = None if np.allclose(obs, self.obs[e][0], atol=1e-4) else 0
        frames = [encode_jpeg(env.render())]
        low, high = env.action_space.low, env.action_space.high
        acts = self.actions[e]
        for t, a in enumerate(acts):
            if self._stop.is_set():
                return None, None
            obs, *_ = env.step(np.clip(a, low, high))
            frames.append(encode_jpeg(env.render()))
            if bad is None and t + 1 < len(self.obs[e]) and not np.allclose(obs, self.obs[e][t + 1], atol=1e-3):
                bad = t + 1
        return frames, bad
