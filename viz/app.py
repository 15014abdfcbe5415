"""The viewer: a viser server, the scene (MuJoCo bodies or Box2D frames), the timeline and the
panels, and one render loop that draws whatever the timeline marks dirty.

    viewer = Viewer(model, trajectories, host="127.0.0.1", port=8080)
    viewer.start()          # render loop on a thread; the server already listens
    print(viewer.url)
    ...
    viewer.stop()           # stops the loop and the server, frees the port

The side panels (reward, latent dynamics, training) are the list viz.panels.PANELS; the viewer
builds, renders, reloads and stops each through viz.panels.base.Panel. `reload(model, traj)`
swaps in a newer checkpoint of the same run (kippo view --follow, viz.follow) in the same server:
the browser stays connected and the timeline keeps its episode and frame where they still exist.
"""

from __future__ import annotations

import contextlib
import io
import threading
import time
import traceback
from typing import Optional

import numpy as np
import viser

from viz import data as vdata
from viz.panels import PANELS, PredictionChart
from viz.timeline import Timeline

GHOST_TINT = (192, 38, 211)  # panels.PREDICTED
GHOST_OPACITY = 0.4
LOOP_HZ = 60.0


class Viewer:
    def __init__(self, model, trajectories, host: str = "127.0.0.1", port: int = 8080, horizon: Optional[int] = None,
                 center_agent: bool = True, analysis: bool = True, baseline: bool = False, env_map: bool = False):
        self.model = model
        self.traj = trajectories
        self.episodes = vdata.split_episodes(trajectories)
        if not self.episodes:
            raise vdata.ViewError("the trajectories hold no complete step to show")
        self.has_latent = bool(model.has_latent_model) and self.episodes[0].latents is not None
        # the ghost, the prediction chart and the latent branch: the learned predictor `kippo inspect` scores
        self.predictor = vdata.make_predictor(model) if self.has_latent else None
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
        env = self.model.make_env()
        try:
            from viz.box2d_frames import is_box2d
            u = env.unwrapped
            mj_model = getattr(u, "model", None)
            if self.traj.qpos is not None and mj_model is not None and type(mj_model).__module__.startswith("mujoco"):
                self.kind = "mujoco"
            elif is_box2d(env):
                self.kind = "frames"
            else:
                self.kind = "none"
        finally:
            env.close()

        ep0 = self.episodes[0]
        self.scene_root = s.scene.add_frame("/world", show_axes=False)
        self.robot = self.ghost = self.frames = self.image = None
        self.skip: Optional[int] = None
        self.center_body: Optional[int] = None
        dim_names = [f"obs[{i}]" for i in range(self.model.obs_dim)]
        self._latent_place = ((0.0, 0.0, 0.5), 0.5)
        if self.kind == "mujoco":
            dim_names = self._build_mujoco(mj_model, center_agent)
        elif self.kind == "frames":
            self._build_frames()
        else:
            self._latent_place = self._place_camera_and_latent(np.array([0.0, -0.5, 0.0]), np.array([1.0, 0.5, 1.0]))

        with s.gui.add_folder("Run"):
            self.info = s.gui.add_markdown(self._info_text())
            self.follow_md = s.gui.add_markdown("")  # what --follow is doing (viz.follow)

        self.timeline = Timeline(s, [ep.length for ep in self.episodes], self.model.dt,
                                 returns=[float(ep.rewards.sum()) for ep in self.episodes],
                                 seeds=[ep.seed for ep in self.episodes] if ep0.seed is not None else None)

        self.center_checkbox = None
        if self.center_body is not None:
            with s.gui.add_folder("View"):
                self.center_checkbox = s.gui.add_checkbox("Centre the agent", initial_value=True,
                                                          hint="keep the agent centred: the scene moves under the camera")
                self.center_checkbox.on_update(lambda _: self._force.set())
        if self.kind == "none":
            s.gui.add_markdown(f"*{self.model.env_id} has no 3D scene here (neither MuJoCo nor Box2D): charts only.*")

        self.latent_view = None
        with s.gui.add_folder("Prediction"):
            if self.has_latent:
                self.horizon_slider = s.gui.add_slider("Horizon H", min=1, max=max(64, self.horizon), step=1,
                                                       initial_value=self.horizon)
                self.ghost_checkbox = s.gui.add_checkbox("Ghost (predicted state)", initial_value=self.ghost is not None,
                                                         disabled=self.ghost is None)
                self.ghost_step = s.gui.add_slider("Ghost at step t+k, k", min=1, max=max(64, self.horizon), step=1,
                                                   initial_value=self.horizon, disabled=self.ghost is None)
                self.latent_checkbox = s.gui.add_checkbox("Latent view", initial_value=True)
                note = ("ghost: magenta, the model's prediction of step t+k decoded to qpos/qvel "
                        "(the root coordinates the observation omits, e.g. x, from the actual frame)" if self.ghost is not None else
                        "no ghost: " + ("this env is not a MuJoCo scene" if self.kind != "mujoco" else
                                        "the observation is not [qpos[skip:], qvel]"))
                s.gui.add_markdown(f"<small>{note}</small>")
                for h in (self.horizon_slider, self.ghost_checkbox, self.ghost_step, self.latent_checkbox):
                    h.on_update(lambda _: self._force.set())
                self.pred_chart = PredictionChart(s.gui, dim_names)
                self.pred_chart.dropdown.on_update(lambda _: self._force.set())
            else:
                s.gui.add_markdown("No latent model in this checkpoint (a PPO/RPO baseline): nothing to predict.")
                self.pred_chart = None
        if self.has_latent:
            from viz.latent_view import LatentView
            pos, hs = self._latent_place
            self.latent_view = LatentView(s, "/latent", self._latent_pca(), half_size=hs, position=pos)

        self.panels = [P(self) for P in PANELS]

    def panel(self, title: str):
        """The side panel with this title (viz.panels.PANELS)."""
        return next(p for p in self.panels if p.title == title)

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

    def _latent_pca(self):
        return vdata.latent_pca(np.concatenate([ep.latents for ep in self.episodes]), n=3)

    def _place_camera_and_latent(self, lo: np.ndarray, hi: np.ndarray) -> tuple[tuple, float]:
        """Initial camera for the agent's box [lo, hi] (scene coordinates) with the latent view
        left of it, the pair in the part of the page the control panel leaves free (viser's
        vertical field of view is 75 degrees). Returns the latent view's (centre, half-size)."""
        side = max(float(np.max(hi - lo)), 0.3)
        cz = float(0.5 * (lo[2] + hi[2]))
        hs = 0.45 * min(max(float(hi[2] - lo[2]), 0.3), side)  # as tall as the agent (a Box2D frame: its height)
        lat = (float(lo[0]) - 0.1 * side - 1.2 * hs, 0.0, cz)
        x0 = lat[0] - hs if self.has_latent else float(lo[0])
        z0, z1 = min(float(lo[2]), cz - hs), max(float(hi[2]), cz + hs)
        width, height = float(hi[0]) - x0, z1 - z0
        d = max(1.05 * width, 1.3 * height, 1.0)
        look = np.array([0.5 * (x0 + float(hi[0])) + 0.3 * d, 0.0, 0.5 * (z0 + z1)])
        s = self.server
        s.initial_camera.look_at = tuple(look)
        s.initial_camera.position = tuple(look + np.array([0.0, -d, 0.2 * d]))
        s.initial_camera.up = (0.0, 0.0, 1.0)
        return lat, hs

    def _build_mujoco(self, mj_model, center_agent: bool):
        from viz.mujoco_scene import (MujocoScene, joint_obs_names, obs_qpos_skip, root_joint_body, scene_bounds)

        s = self.server
        ep0 = self.episodes[0]
        self.robot = MujocoScene(s, mj_model, "/world/robot")
        lo, hi, has_plane = scene_bounds(mj_model, ep0.qpos[0])
        size = float(np.max(hi - lo))
        if not has_plane:
            s.scene.add_grid("/world/grid", width=max(4.0, 4 * size), height=max(4.0, 4 * size),
                             cell_size=0.25, section_size=1.0, position=(0.0, 0.0, float(lo[2])))
        else:
            s.scene.add_grid("/world/grid", width=40.0, height=40.0, cell_size=0.5, section_size=1.0,
                             position=(0.0, 0.0, 0.002), plane_opacity=0.0)
        self.center_body = root_joint_body(mj_model) if center_agent else None
        self.skip = obs_qpos_skip(mj_model, self.model.obs_dim, np.concatenate([e.obs_raw for e in self.episodes]),
                                  np.concatenate([e.qpos for e in self.episodes]),
                                  np.concatenate([e.qvel for e in self.episodes]))
        if self.has_latent and self.skip is not None:
            self.ghost = MujocoScene(s, mj_model, "/world/ghost", opacity=GHOST_OPACITY, tint=GHOST_TINT, static=False)
        if self.center_body is not None:  # the scene is shifted to keep the root body at x = y = 0
            root = self.robot.forward(ep0.qpos[0]).xpos[self.center_body]
            lo, hi = lo - [root[0], root[1], 0.0], hi - [root[0], root[1], 0.0]
        self._latent_place = self._place_camera_and_latent(lo, hi)
        return joint_obs_names(mj_model, self.model.obs_dim, self.skip)

    def _build_frames(self) -> None:
        s = self.server
        self.frames = self._frame_replayer()
        self._image_w, self._image_h = 6.0, 4.0
        placeholder = np.full((40, 60, 3), 235, dtype=np.uint8)
        # viser draws an image in its local xy plane with the top row towards local -y, seen from
        # local -z: -90 deg about x stands it upright (top up, +z) facing a camera at -y.
        c = np.cos(np.pi / 4)
        self.image = s.scene.add_image("/frame", placeholder, render_width=self._image_w, render_height=self._image_h,
                                       wxyz=(c, -c, 0.0, 0.0), position=(0.0, 0.0, self._image_h / 2),
                                       format="jpeg", cast_shadow=False, receive_shadow=False)
        self._image_key: Optional[tuple[int, int]] = None
        self._image_size_set = False
        self._latent_place = self._place_camera_and_latent(np.array([-self._image_w / 2, 0.0, 0.0]),
                                                           np.array([self._image_w / 2, 0.0, self._image_h]))

    def _frame_replayer(self):
        from viz.box2d_frames import FrameReplayer
        return FrameReplayer(self.model.make_env, [ep.seed for ep in self.episodes],
                             [ep.actions for ep in self.episodes], [ep.states_raw for ep in self.episodes],
                             on_ready=lambda e: self._force.set())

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
        for p in self.panels:
            p.start()
        return self

    def stop(self) -> None:
        for f in self.on_stop:
            f()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.frames is not None:
            self.frames.stop()
        for p in self.panels:
            p.stop()
        self.server.stop()

    def reload(self, model, trajectories) -> None:
        """Show a newer checkpoint of the same run: its rollouts, predictor, latent PCA and
        panels, in the scene and GUI already on screen (the bodies and the controls stay; the
        browser stays connected). The timeline keeps its episode, frame and playback where the
        new episodes still have them."""
        if (model.env_id, model.algo) != (self.model.env_id, self.model.algo):
            raise vdata.ViewError(f"the checkpoint now holds {model.algo} on {model.env_id}, not "
                                  f"{self.model.algo} on {self.model.env_id}: restart kippo view")
        episodes = vdata.split_episodes(trajectories)
        if not episodes:
            raise vdata.ViewError("the newer checkpoint's rollout holds no complete step to show")
        predictor = vdata.make_predictor(model) if self.has_latent else None
        with self._render_lock:
            self.model, self.traj, self.episodes, self.predictor = model, trajectories, episodes, predictor
            with self.server.atomic():
                self.info.content = self._info_text()
                self.timeline.set_episodes([ep.length for ep in episodes], returns=[float(ep.rewards.sum()) for ep in episodes],
                                           seeds=[ep.seed for ep in episodes] if episodes[0].seed is not None else None)
                if self.latent_view is not None:
                    self.latent_view.set_pca(self._latent_pca())
                if self.frames is not None:
                    self.frames.stop()
                    self.frames = self._frame_replayer()
                    self._image_key = None
                for p in self.panels:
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
            ep = self.episodes[e]
            T = ep.length
            pred = None
            if self.has_latent and t < T:
                pred = vdata.predict_from(self.predictor, self.model, ep, t, int(self.horizon_slider.value))
            frame_img = None
            if self.frames is not None:
                frame_img = self.frames.frame(e, t)  # None until replayed: on_ready redraws
            with self.server.atomic():
                if self.robot is not None:
                    self._pose_mujoco(ep, t, pred)
                if self.image is not None and frame_img is not None and self._image_key != (e, t):
                    self._image_key = (e, t)
                    self.image.image = frame_img
                    if not self._image_size_set:
                        self._image_size_set = True
                        h, w = frame_img.shape[:2]
                        self._image_h = self._image_w * h / w
                        self.image.render_height = self._image_h
                        self.image.position = (0.0, 0.0, self._image_h / 2)
                for p in self.panels:
                    p.render(e, t, pred)
                if self.pred_chart is not None:
                    self.pred_chart.update(pred)
                if self.latent_view is not None:
                    shown = bool(self.latent_checkbox.value)
                    self.latent_view.set_visible(shown)
                    if shown:
                        self.latent_view.update(e, ep.latents, t, None if pred is None else pred.latents)
            self.rendered_frames += 1
            self.last_rendered = (e, t)
            if self.first_frame_time is None:
                self.first_frame_time = time.monotonic()

    def _pose_mujoco(self, ep, t: int, pred) -> None:
        T = ep.length
        self.robot.pose(ep.qpos[t], ep.qvel[t])
        if self.center_body is not None and self.center_checkbox.value:
            p = self.robot.data.xpos[self.center_body]
            self.scene_root.position = (-float(p[0]), -float(p[1]), 0.0)
        elif self.center_body is not None:
            self.scene_root.position = (0.0, 0.0, 0.0)
        if self.ghost is None:
            return
        show = pred is not None and bool(self.ghost_checkbox.value)
        if show:
            from viz.mujoco_scene import obs_to_qpos_qvel
            k = min(int(self.ghost_step.value), len(pred.steps) - 1)
            root = ep.qpos[min(t + k, T - 1)]
            qpos, qvel = obs_to_qpos_qvel(pred.pred_raw[k], self.skip, root, self.robot.model.nq)
            self.ghost.pose(_normalise_quats(self.robot.model, qpos), qvel)
        self.ghost.set_visible(show)


def _normalise_quats(model, qpos: np.ndarray) -> np.ndarray:
    import mujoco
    q = np.array(qpos, dtype=np.float64)
    for j in range(model.njnt):
        t = int(model.jnt_type[j])
        a = int(model.jnt_qposadr[j])
        if t == mujoco.mjtJoint.mjJNT_FREE:
            sl = slice(a + 3, a + 7)
        elif t == mujoco.mjtJoint.mjJNT_BALL:
            sl = slice(a, a + 4)
        else:
            continue
        n = np.linalg.norm(q[sl])
        q[sl] = q[sl] / n if n > 1e-9 else np.array([1.0, 0, 0, 0])
    return q
