"""The viewer: a viser server, the timeline and the parts (viz.parts.Part) it is made of: the
scene (viz.scenes: MuJoCo bodies, Box2D frames or none, picked once by kind) and the side
panels (viz.panels.PANELS, the prediction panel first), and one render loop that draws whatever
the timeline marks dirty.

    viewer = Viewer(model, trajectories, host="127.0.0.1", port=8080)
    viewer.start()          # render loop on a thread; the server already listens
    print(viewer.url)
    ...
    viewer.stop()           # stops the loop and the server, frees the port

Each frame the prediction panel predicts from that frame and every part draws it; the viewer
builds, renders, reloads and stops each part the same way and never learns what a part draws.
`reload(model, traj)` swaps in a newer checkpoint of the same run (kippo view --follow,
viz.follow) in the same server: the browser stays connected and the timeline keeps its episode
and frame where they still exist.
"""

from __future__ import annotations

import contextlib
import io
import threading
import time
import traceback
from typing import Optional

import viser

from viz import data as vdata
from viz.panels import PANELS, PredictionPanel
from viz.scenes import make_scene, place_camera_and_latent
from viz.timeline import Timeline

LOOP_HZ = 60.0


class Viewer:
    def __init__(self, model, trajectories, host: str = "127.0.0.1", port: int = 8080, horizon: Optional[int] = None,
                 center_agent: bool = True, analysis: bool = True, baseline: bool = False, env_map: bool = False):
        self.model = model
        self.traj = trajectories
        self.episodes = vdata.split_episodes(trajectories)
        if not self.episodes:
            raise vdata.ViewError("the trajectories hold no complete step to show")
        # the ghost, the prediction chart and the latent branch: the learned predictor `kippo inspect` scores
        self.has_latent = bool(model.has_latent_model) and self.episodes[0].latents is not None
        train_h = int((model.config or {}).get("horizon") or 3)
        self.horizon = int(horizon) if horizon else max(10, 4 * train_h)
        self.analysis, self.baseline = analysis, baseline
        self.reloads = 0  # newer checkpoints swapped in (--follow)
        self.on_stop: list = []  # callables run first by stop() (e.g. viz.follow's poller)
        self.follower = None  # viz.follow.CheckpointFollower under --follow
        self.stage_times: dict[str, float] = {}  # seconds per start-up stage (viz.cli.build_viewer)
        self.rendered_frames = 0
        self.last_rendered: Optional[tuple[int, int]] = None
        self.first_frame_time: Optional[float] = None
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._render_lock = threading.Lock()
        self._force = threading.Event()

        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner; the caller prints the URL
            self.server = viser.ViserServer(host=host, port=port, label="kippo view", verbose=False)
        try:
            self._build(center_agent, env_map)
        except BaseException:
            self.server.stop()
            raise

    # ---- building ---------------------------------------------------------------------------
    def _build(self, center_agent: bool, env_map: bool) -> None:
        s = self.server
        s.gui.configure_theme(control_width="large", show_share_button=False, dark_mode=False)
        s.scene.set_up_direction("+z")
        if not env_map:
            # viser's default HDRI lighting costs a browser without a GPU ~10 s before the first
            # frame (its prefiltering runs in software); plain lights draw at once
            s.scene.configure_environment_map(None)
            s.scene.add_light_hemisphere("/lights/hemisphere", sky_color=(255, 255, 255), ground_color=(120, 120, 120),
                                         intensity=1.6)
        with s.gui.add_folder("Run"):
            self.info = s.gui.add_markdown(self._info_text())
            self.follow_md = s.gui.add_markdown("")  # what --follow is doing (viz.follow)
        ep0 = self.episodes[0]
        self.timeline = Timeline(s, [ep.length for ep in self.episodes], self.model.dt,
                                 returns=[float(ep.rewards.sum()) for ep in self.episodes],
                                 seeds=[ep.seed for ep in self.episodes] if ep0.seed is not None else None,
                                 drivers=[ep.driver for ep in self.episodes])
        self.scene = make_scene(self, center_agent)
        # (centre, half-size) of the latent view, left of the agent; the camera looks at both
        self.latent_place = place_camera_and_latent(s, *self.scene.bounds, self.has_latent)
        self.panels = [P(self) for P in PANELS]
        self.prediction = next(p for p in self.panels if isinstance(p, PredictionPanel))  # predicts each frame
        self.parts = [self.scene, *self.panels]

    def panel(self, title: str):
        """The side panel with this title (viz.panels.PANELS)."""
        return next(p for p in self.panels if p.title == title)

    def redraw(self) -> None:
        """Draw the frame on screen again at the next loop (a control changed, a frame arrived)."""
        self._force.set()

    def _info_text(self) -> str:
        m = self.model
        lines = [f"**{m.env_id}** · {m.algo.upper()} · iteration {m.ckpt.get('iteration')}, step "
                 f"{m.ckpt.get('global_step')}",
                 f"{len(self.episodes)} episodes, returns "
                 + ", ".join(f"{float(ep.rewards.sum()):.1f}" for ep in self.episodes[:8])
                 + (" …" if len(self.episodes) > 8 else "")]
        if not self.has_latent:
            lines.append(f"*This {m.algo.upper()} checkpoint has no latent model: no prediction, "
                         "ghost, latent view or spectrum.*")
        return "  \n".join(lines)

    # ---- what tests and notebooks look at, in the parts that hold it ----------------------------
    kind = property(lambda self: self.scene.kind)
    robot = property(lambda self: self.scene.robot)  # viz.mujoco_scene.MujocoScene of the recorded state
    ghost = property(lambda self: self.scene.ghost)  # ... of the predicted state
    scene_root = property(lambda self: self.scene.scene_root)
    center_body = property(lambda self: self.scene.center_body)
    skip = property(lambda self: self.scene.skip)
    frames = property(lambda self: self.scene.frames)  # viz.box2d_frames.FrameReplayer
    image = property(lambda self: self.scene.image)
    _image_key = property(lambda self: self.scene.image_key)
    predictor = property(lambda self: self.prediction.predictor)
    pred_chart = property(lambda self: self.prediction.chart)
    latent_view = property(lambda self: self.prediction.latent_view)
    horizon_slider = property(lambda self: self.prediction.horizon_slider)
    ghost_step = property(lambda self: self.prediction.ghost_step_slider)

    # ---- running ------------------------------------------------------------------------------
    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        shown = "127.0.0.1" if host in ("0.0.0.0", "") else ("[" + host + "]" if ":" in host else host)
        return f"http://{shown}:{self.port}"

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def start(self) -> "Viewer":
        self.render(0, 0)
        self._thread = threading.Thread(target=self._loop, name="kippo-view-render", daemon=True)
        self._thread.start()
        for p in self.parts:
            p.start()
        return self

    def stop(self) -> None:
        for f in self.on_stop:
            f()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for p in self.parts:
            p.stop()
        self.server.stop()

    def reload(self, model, trajectories) -> None:
        """Show a newer checkpoint of the same run: its rollouts, and every part told (the
        predictor, the latent PCA, the Box2D frames, the panels), in the scene and GUI already on
        screen (the bodies and the controls stay; the browser stays connected). The timeline
        keeps its episode, frame and playback where the new episodes still have them."""
        if (model.env_id, model.algo) != (self.model.env_id, self.model.algo):
            raise vdata.ViewError(f"the checkpoint now holds {model.algo} on {model.env_id}, not "
                                  f"{self.model.algo} on {self.model.env_id}: restart kippo view")
        episodes = vdata.split_episodes(trajectories)
        if not episodes:
            raise vdata.ViewError("the newer checkpoint's rollout holds no complete step to show")
        with self._render_lock:
            self.model, self.traj, self.episodes = model, trajectories, episodes
            with self.server.atomic():
                self.info.content = self._info_text()
                self.timeline.set_episodes([ep.length for ep in episodes], returns=[float(ep.rewards.sum()) for ep in episodes],
                                           seeds=[ep.seed for ep in episodes] if episodes[0].seed is not None else None)
                for p in self.parts:
                    p.reload()
            self.reloads += 1
        self._force.set()

    def wait(self) -> None:
        """Block until stop() (or KeyboardInterrupt)."""
        while not self._stop.is_set():
            time.sleep(0.2)

    def _loop(self) -> None:
        period = 1.0 / LOOP_HZ
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                todo = self.timeline.tick(t0)
                if todo is None and self._force.is_set():
                    todo = (self.timeline.episode, self.timeline.frame)
                if todo is not None:
                    self._force.clear()
                    self.render(*todo)
            except Exception:
                self.errors.append(traceback.format_exc())
                print(self.errors[-1])
                time.sleep(0.5)
            time.sleep(max(0.0, period - (time.monotonic() - t0)))

    # ---- one frame ----------------------------------------------------------------------------
    def render(self, e: int, t: int) -> None:
        with self._render_lock:
            pred = self.prediction.predict(e, t)
            with self.server.atomic():
                for p in self.parts:
                    p.render(e, t, pred)
            self.rendered_frames += 1
            self.last_rendered = (e, t)
            if self.first_frame_time is None:
                self.first_frame_time = time.monotonic()
