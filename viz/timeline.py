"""Playback state and its GUI: frame slider, play/pause, speed, loop, step -1/+1, episode selector.

GUI callbacks only change the state and mark it dirty; the viewer's one render loop asks
`tick()` for the frame to show and renders it. Setting a handle's `.value` from Python runs its
callbacks again (viser calls them synchronously), so writes from here happen under `_syncing`
and the callbacks ignore events that come from Python (client_id None) while it is set.
"""

from __future__ import annotations

import threading
import time
from typing import Optional, Sequence

import viser

SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x")


class Timeline:
    def __init__(self, server: viser.ViserServer, lengths: Sequence[int], dt: float,
                 returns: Optional[Sequence[float]] = None, seeds: Optional[Sequence[int]] = None,
                 drivers: Optional[Sequence[str]] = None):
        if not lengths or min(lengths) < 1:
            raise ValueError("the timeline needs at least one episode with at least one step")
        self.lengths = [int(n) for n in lengths]
        self.dt = float(dt)
        self._lock = threading.RLock()
        self._syncing = False
        self.episode = 0
        self.frame = 0
        self.playing = False
        self.speed = 1.0
        self.loop = True
        self.dirty = True
        self._play_clock: Optional[float] = None  # wall time of the last advance while playing
        self._carry = 0.0  # fractional frames not yet shown

        gui = server.gui
        self._drivers = list(drivers) if drivers and any(drivers) else None
        self._ep_labels = self._labels(returns, seeds)
        with gui.add_folder("Timeline"):
            self.label = gui.add_markdown(self._label_text())
            self.ep_dropdown = gui.add_dropdown("Episode", self._ep_labels, initial_value=self._ep_labels[0])
            self.slider = gui.add_slider("Frame", min=0, max=max(self.lengths[0] - 1, 1), step=1, initial_value=0,
                                         disabled=self.lengths[0] <= 1)
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.step_buttons = gui.add_button_group("Step", ("-1", "+1"))
            self.speed_dropdown = gui.add_dropdown("Speed", SPEEDS, initial_value="1x")
            self.loop_checkbox = gui.add_checkbox("Loop", initial_value=True)

        @self.slider.on_update
        def _(event) -> None:
            if self._syncing and event.client_id is None:  # our own write from _sync_gui
                return
            with self._lock:
                self.frame = int(self.slider.value)
                self.dirty = True

        @self.ep_dropdown.on_update
        def _(event) -> None:
            if self._syncing and event.client_id is None:
                return
            self.set_episode(self._ep_labels.index(self.ep_dropdown.value))

        @self.play_button.on_click
        def _(_) -> None:
            self.set_playing(not self.playing)

        @self.step_buttons.on_click
        def _(event) -> None:
            self.set_playing(False)
            self.step(-1 if event.target.value == "-1" else 1)

        @self.speed_dropdown.on_update
        def _(_) -> None:
            with self._lock:
                self.speed = float(self.speed_dropdown.value.rstrip("x"))

        @self.loop_checkbox.on_update
        def _(_) -> None:
            with self._lock:
                self.loop = bool(self.loop_checkbox.value)

    def _labels(self, returns: Optional[Sequence[float]], seeds: Optional[Sequence[int]]) -> list[str]:
        def ep_label(i: int) -> str:
            s = f"episode {i}: {self.lengths[i]} steps"
            if self._drivers is not None:
                s = f"{self._drivers[i]}, {s}"
            if returns is not None:
                s += f", return {returns[i]:.1f}"
            if seeds is not None:
                s += f" (seed {seeds[i]})"
            return s
        return [ep_label(i) for i in range(len(self.lengths))]

    # ---- state changes (from callbacks, tests or the loop) -----------------------------------
    def set_episodes(self, lengths: Sequence[int], returns: Optional[Sequence[float]] = None,
                     seeds: Optional[Sequence[int]] = None) -> None:
        """Other episodes (a newer checkpoint's rollouts): the episode and frame shown stay where
        they exist (else the last ones that do), and so does playback."""
        if not lengths or min(lengths) < 1:
            raise ValueError("the timeline needs at least one episode with at least one step")
        with self._lock:
            self.lengths = [int(n) for n in lengths]
            self._ep_labels = self._labels(returns, seeds)
            self.episode = min(self.episode, len(self.lengths) - 1)
            self.frame = min(self.frame, self.length - 1)
            self._syncing = True
            try:
                self.ep_dropdown.options = self._ep_labels
            finally:
                self._syncing = False
            self.dirty = True

    @property
    def length(self) -> int:
        return self.lengths[self.episode]

    def set_frame(self, frame: int) -> None:
        with self._lock:
            self.frame = max(0, min(int(frame), self.length - 1))
            self.dirty = True

    def step(self, delta: int) -> None:
        with self._lock:
            f = self.frame + delta
            if self.loop:
                f %= self.length
            self.set_frame(f)

    def set_episode(self, episode: int) -> None:
        with self._lock:
            self.episode = max(0, min(int(episode), len(self.lengths) - 1))
            self.frame = 0
            self._carry = 0.0
            self.dirty = True

    def set_playing(self, playing: bool) -> None:
        with self._lock:
            self.playing = bool(playing)
            self._play_clock = time.monotonic() if playing else None
            self._carry = 0.0
            self.dirty = True

    # ---- the render loop's side ----------------------------------------------------------------
    def tick(self, now: Optional[float] = None) -> Optional[tuple[int, int]]:
        """Advance playback to wall time `now`; (episode, frame) when something must be drawn,
        else None. Also brings the GUI (slider, labels, button) in line with the state."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if self.playing and self._play_clock is not None:
                self._carry += (now - self._play_clock) * self.speed / self.dt
                self._play_clock = now
                n = int(self._carry)
                if n > 0:
                    self._carry -= n
                    f = self.frame + n
                    if f >= self.length:
                        if self.loop:
                            f %= self.length
                        else:
                            f = self.length - 1
                            self.playing = False
                    if f != self.frame:
                        self.frame = f
                        self.dirty = True
            if not self.dirty:
                return None
            self.dirty = False
            ep, fr = self.episode, self.frame
            self._sync_gui()
            return ep, fr

    def _sync_gui(self) -> None:
        self._syncing = True
        try:
            n = self.length
            if self.slider.max != max(n - 1, 1):
                self.slider.max = max(n - 1, 1)
                self.slider.disabled = n <= 1
            self.slider.value = self.frame
            self.ep_dropdown.value = self._ep_labels[self.episode]
            self.play_button.label = "Pause" if self.playing else "Play"
            self.play_button.icon = viser.Icon.PLAYER_PAUSE if self.playing else viser.Icon.PLAYER_PLAY
            self.label.content = self._label_text()
        finally:
            self._syncing = False

    def _label_text(self) -> str:
        return (f"**frame** {self.frame} / {self.length - 1} &nbsp; **episode** {self.episode + 1} / "
                f"{len(self.lengths)} &nbsp; t = {self.frame * self.dt:.2f} s")
