"""viz: `kippo view` in a real browser (headless Debian chromium through playwright, WebGL by
SwiftShader), plus the pieces it is made of.

Screenshots and the time-to-first-frame measurement go to $KIPPO_VIZ_ARTIFACTS (default
/tmp/kippo_viz_artifacts). The browser tests never skip: without chromium they fail and say how
to get it.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = os.environ.get("KIPPO_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-dev-shm-usage", "--disable-gpu-sandbox"]
ARTIFACTS = Path(os.environ.get("KIPPO_VIZ_ARTIFACTS", "/tmp/kippo_viz_artifacts"))
VIEWPORT = {"width": 1200, "height": 760}
MIN_VARIANCE = 20.0  # per-pixel variance of the 3D-canvas region; a blank canvas is ~0
REPO = Path(__file__).resolve().parents[1]


# ---- fixtures ---------------------------------------------------------------------------------

def _train(run_dir: Path, env_id: str, algo: str = "kippo") -> str:
    from kippo.config import TrainConfig
    from kippo.training import train

    cfg = TrainConfig(env_id=env_id, algo=algo, total_timesteps=256, num_steps=256, num_minibatches=2,
                      update_epochs=1, run_dir=str(run_dir), progress=False, track_tensorboard=False,
                      latent_dim=8, hidden_size=32)
    train(cfg)
    return str(run_dir)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("viz_runs")
    return {
        "ip": _train(root / "ip", "InvertedPendulum-v4"),
        "ll": _train(root / "ll", "LunarLanderContinuous-v3"),
        "ip_ppo": _train(root / "ip_ppo", "InvertedPendulum-v4", algo="ppo"),
        "hop": _train(root / "hop", "Hopper-v4"),
    }


@pytest.fixture(scope="module")
def browser():
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"chromium not found at {CHROMIUM}: the viewer's browser tests need it. Run .ci/run, or "
                    "`apt-get update && apt-get install -y chromium` (Debian's chromium; playwright's own "
                    "browser downloads do not work offline). KIPPO_CHROMIUM overrides the path.")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as e:  # pragma: no cover
        pytest.fail(f"the playwright python package is missing ({e}): `uv sync` installs the dev group")
    pw = sync_playwright().start()
    b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
    yield b
    b.close()
    pw.stop()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _port_is_free(port: int) -> bool:
    """Can a new server bind and listen on it (with SO_REUSEADDR, as viser's does)?"""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind(("127.0.0.1", port))
        s.listen(1)
        return True
    except OSError:
        return False
    finally:
        s.close()


def _canvas_variance(png: bytes) -> float:
    """Pixel variance of the part of the page only the 3D canvas covers (left of the control
    panel, below the software-rendering notice)."""
    import io

    from PIL import Image
    img = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float64)
    h, w = img.shape
    return float(img[int(0.22 * h):, : int(0.68 * w)].var())


def _open(browser, url: str):
    """A page on the viewer; requests anywhere but the viewer itself are blocked and recorded."""
    page = browser.new_page(viewport=VIEWPORT)
    external: list[str] = []

    def route(r):
        if r.request.url.startswith(url) or r.request.url.startswith(url.replace("http", "ws")) \
                or r.request.url.startswith("data:"):
            r.continue_()
        else:
            external.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    page.goto(url)
    return page, external


# the waits below are upper bounds on polls for an event: a loaded 2-core machine (software WebGL,
# a render thread competing for the GIL) may need several times what an idle one does, and a
# longer bound costs nothing when the event comes
TIMEOUT_SCALE = float(os.environ.get("KIPPO_TEST_TIMEOUT_SCALE", "3"))


def _wait(cond, timeout: float, what: str, step: float = 0.05):
    t0 = time.monotonic()
    timeout *= TIMEOUT_SCALE
    while time.monotonic() - t0 < timeout:
        v = cond()
        if v:
            return v
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def _wait_rendered(page, name: str, timeout: float = 40.0) -> tuple[float, bytes]:
    """Poll screenshots until the canvas shows something; save the last one."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    var, png = 0.0, b""
    while time.monotonic() - t0 < timeout * TIMEOUT_SCALE:
        png = page.screenshot()
        var = _canvas_variance(png)
        if var > MIN_VARIANCE:
            break
        time.sleep(0.25)
    (ARTIFACTS / name).write_bytes(png)
    assert var > MIN_VARIANCE, f"canvas looks blank (variance {var:.1f}); screenshot at {ARTIFACTS / name}"
    return var, png


def _viewer(run: str, **kw):
    from viz.cli import ViewConfig, build_viewer
    return build_viewer(ViewConfig(checkpoint=run, port=_free_port(), **kw))


def _wait_frame(viewer, ep: int, frame: int, timeout: float = 10.0) -> None:
    _wait(lambda: viewer.last_rendered == (ep, frame), timeout, f"frame {(ep, frame)} to render")


# ---- browser tests ------------------------------------------------------------------------------

def _last_screenshot_and_close(page, v, external: list, name: str) -> None:
    """The end of a browser test: a screenshot, nothing loaded from outside, no viewer errors."""
    page.screenshot(path=str(ARTIFACTS / name))
    assert not external, f"the page tried to load from outside the viewer: {external[:5]}"
    assert not v.errors, v.errors[0]
    page.close()


@pytest.mark.browser
@pytest.mark.slow
def test_mujoco_viewer_in_browser(runs, browser):
    v = _viewer(runs["ip"], episodes=2, baselines=False)
    port = v.port
    try:
        assert v.kind == "mujoco" and v.has_latent and v.ghost is not None and v.latent_view is not None
        assert v.url == f"http://127.0.0.1:{port}"
        page, external = _open(browser, v.url)
        _wait(lambda: v.server.get_clients(), 30, "the browser to connect")
        _wait_rendered(page, "mujoco_inverted_pendulum.png")

        # the frame drives the posed bodies (server side)
        _wait_frame(v, 0, 0)
        pos0 = v.robot.body_positions()
        last = v.timeline.length - 1
        v.timeline.set_frame(last)
        _wait_frame(v, 0, last)
        pos1 = v.robot.body_positions()
        assert np.abs(pos1 - pos0).max() > 1e-6, "changing the frame did not move the bodies"
        ep = v.episodes[0]
        v.robot.forward(ep.qpos[last], ep.qvel[last])
        np.testing.assert_allclose(pos1[1:], v.robot.data.xpos[1:], atol=1e-9)

        # the GUI drives the timeline: "+1" in the browser steps (and wraps with loop on)
        page.get_by_role("button", name="+1").click()
        _wait_frame(v, 0, 0)
        page.get_by_role("button", name="Play").click()
        _wait(lambda: v.timeline.playing and v.last_rendered[1] > 0, 10, "playback to advance")
        v.timeline.set_playing(False)
        v.timeline.set_episode(1)
        _wait_frame(v, 1, 0)
        assert v.timeline.ep_dropdown.value.startswith("episode 1")
        assert v.ghost.frames[1].visible
        _last_screenshot_and_close(page, v, external, "mujoco_inverted_pendulum_episode1.png")
    finally:
        v.stop()
    _wait(lambda: _port_is_free(port), 10, "the viewer's port to be released after stop()")


@pytest.mark.browser
@pytest.mark.slow
def test_box2d_viewer_in_browser(runs, browser):
    v = _viewer(runs["ll"], episodes=1, baselines=False)
    port = v.port
    try:
        assert v.kind == "frames" and v.robot is None
        import viser.transforms as vtf
        R = vtf.SO3(np.asarray(v.image.wxyz))  # upright (checked by eye: viser puts row 0 at local -y)
        np.testing.assert_allclose(R.apply(np.array([0.0, -1.0, 0.0])), [0, 0, 1], atol=1e-9)
        _wait(lambda: v.frames.ready(0), 30, "the replayed Box2D frames")
        assert v.frames.mismatch[0] is None, f"replay diverged from the recording at step {v.frames.mismatch[0]}"
        page, external = _open(browser, v.url)
        _wait(lambda: v.server.get_clients(), 30, "the browser to connect")
        _wait(lambda: v._image_key == (0, 0), 10, "the first frame image")
        img0 = np.array(v.image.image)
        _wait_rendered(page, "box2d_lunar_lander.png")
        last = v.timeline.length - 1
        v.timeline.set_frame(last)
        _wait_frame(v, 0, last)
        assert v._image_key == (0, last)
        assert np.abs(np.asarray(v.image.image, np.int16) - img0).max() > 0, "the frame image did not change"
        _last_screenshot_and_close(page, v, external, "box2d_lunar_lander_last_frame.png")
    finally:
        v.stop()
    _wait(lambda: _port_is_free(port), 10, "the port to be released")


@pytest.mark.browser
@pytest.mark.slow
def test_kippo_view_cli_busy_port_and_time_to_first_frame(runs, browser):
    """The real command in a subprocess: a busy port moves on and the printed URL is the real
    one; time from `kippo view` start to the first rendered frame in the browser is recorded."""
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "kippo.cli", "view", runs["ip"], "--port", str(port),
                             "--episodes", "1", "--no-baselines"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    out: list[str] = []
    try:
        url = None
        while url is None:
            line = proc.stdout.readline()
            if not line:
                raise AssertionError("kippo view exited before printing a URL:\n" + "".join(out))
            out.append(line)
            m = re.search(r"open (http://\S+)", line)
            url = m.group(1) if m else None
        t_url = time.monotonic() - t0
        real_port = int(url.rsplit(":", 1)[1])
        assert real_port != port and "was busy" in "".join(out), "".join(out)
        page, external = _open(browser, url)
        _wait_rendered(page, "kippo_view_cli.png")
        t_frame = time.monotonic() - t0
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        (ARTIFACTS / "time_to_first_frame.json").write_text(json.dumps(
            {"url_printed_s": round(t_url, 2), "first_frame_in_browser_s": round(t_frame, 2)}))
        print(f"\nkippo view: URL after {t_url:.1f} s, first rendered frame after {t_frame:.1f} s")
        assert not external, external[:5]
        page.close()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=60) == 0, "".join(out) + proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        busy.close()
    assert _port_is_free(real_port)


# ---- without a browser ---------------------------------------------------------------------------

@pytest.mark.slow
def test_ppo_checkpoint_plays_without_latent_parts(runs):
    v = _viewer(runs["ip_ppo"], episodes=1)
    try:
        assert not v.has_latent and v.latent_view is None and v.ghost is None and v.pred_chart is None
        assert "no latent model" in v.info.content
        _wait_frame(v, 0, 0)
        pos0 = v.robot.body_positions()
        last = v.timeline.length - 1
        v.timeline.set_frame(last)
        _wait_frame(v, 0, last)
        assert np.abs(v.robot.body_positions() - pos0).max() > 1e-6
        assert not v.errors, v.errors[0]
    finally:
        v.stop()


@pytest.mark.slow
def test_hopper_centred_and_ghost(runs):
    """Locomotion: the scene keeps the torso centred (--center-agent); obs = [qpos[1:], clipped qvel] is recognised, so
    the predicted state is drawn as a ghost with the actual frame's root x."""
    v = _viewer(runs["hop"], episodes=1, baselines=False)
    try:
        assert v.center_body is not None and v.skip == 1 and v.ghost is not None
        last = v.timeline.length - 1
        v.timeline.set_frame(last)
        _wait_frame(v, 0, last)
        torso = v.robot.data.xpos[v.center_body]
        np.testing.assert_allclose(v.scene_root.position, [-torso[0], -torso[1], 0.0], atol=1e-9)
        v.timeline.set_frame(0)
        _wait_frame(v, 0, 0)
        k = min(int(v.ghost_step.value), v.episodes[0].length)
        assert v.ghost.frames[1].visible
        # the ghost's root x is the actual one at t + k; its height comes from the prediction
        np.testing.assert_allclose(v.ghost.data.qpos[0], v.episodes[0].qpos[min(k, last), 0])
        assert not v.errors, v.errors[0]
    finally:
        v.stop()


@pytest.mark.slow
def test_saved_trajectories_and_analysis_panels(runs, tmp_path):
    """--trajectories shows a saved rollout; the spectrum and error-vs-horizon panels come from
    koopman_tools (without the EDMDc baseline here: importing pykoopman alone takes 10-30 s on a
    loaded CI machine; --baselines only adds names to the same koopman_tools call)."""
    import koopman_tools

    model = koopman_tools.load(runs["ip"])
    path = koopman_tools.collect(model, episodes=3, seed=7, progress=False).save(str(tmp_path / "traj.npz"))
    v = _viewer(runs["ip"], trajectories=path, baselines=False)
    try:
        assert len(v.episodes) == 3 and v.episodes[0].seed == 7
        panel = v.panel("Latent dynamics")
        _wait(lambda: panel.done or v.errors, 60, "the analysis panels")
        assert not v.errors, v.errors[0]
        assert "spectral radius" in panel.md.content
    finally:
        v.stop()


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["missing", "not_a_checkpoint", "dir_without_checkpoint", "bad_trajectories"])
def test_bad_input_fails_before_any_server(runs, tmp_path, capsys, monkeypatch, kind):
    import viser

    from viz.cli import view

    def no_server(*a, **k):
        raise AssertionError("a server was started for bad input")

    monkeypatch.setattr(viser, "ViserServer", no_server)
    argv = {"missing": [str(tmp_path / "nope")],
            "not_a_checkpoint": [str(tmp_path / "x.pt")],
            "dir_without_checkpoint": [str(tmp_path)],
            "bad_trajectories": [runs["ip"], "--trajectories", str(tmp_path / "x.pt")]}[kind]
    (tmp_path / "x.pt").write_text("not a checkpoint")
    assert view(argv) == 2
    err = capsys.readouterr().err
    expected = {"missing": "no such checkpoint", "not_a_checkpoint": "not a readable kippo checkpoint",
                "dir_without_checkpoint": "directory without", "bad_trajectories": "not a saved Trajectories"}[kind]
    assert err.startswith("kippo view: error:") and expected in err, err


def test_timeline_guard_speed_and_loop():
    import viser

    from viz.timeline import Timeline

    s = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        calls = []
        tl = Timeline(s, [10, 4], dt=0.125)
        assert tl.tick(0.0) == (0, 0) and tl.tick(0.0) is None
        tl.slider.value = 5  # what a client's slider change does: the callback moves the frame
        assert tl.frame == 5 and tl.tick(0.0) == (0, 5)
        tl._sync_gui()  # the loop's own writes to the handles are guarded: nothing changes or re-marks
        assert not tl.dirty and tl.frame == 5
        tl.set_playing(True)
        tl._play_clock = 100.0
        assert tl.tick(100.25) == (0, 7)  # 0.25 s / dt 0.125 at 1x: 2 frames
        assert tl.tick(100.625) == (0, 0)  # 3 more: past the end, wrapped (loop on)
        tl.speed = 4.0
        assert tl.tick(100.75) == (0, 4)  # 4x
        tl.loop = False
        tl.set_episode(1)
        tl.set_playing(True)
        tl._play_clock = 200.0
        assert tl.tick(200.0) == (1, 0)
        assert tl.tick(210.0) == (1, 3) and not tl.playing  # without loop playback stops at the end
        tl.step(-1)
        assert tl.tick() == (1, 2) and tl.slider.max == 3 and tl.slider.value == 2
        assert tl.play_button.label == "Play"
    finally:
        s.stop()


def test_mujoco_scene_builds_every_geom_type():
    import mujoco
    import viser

    from viz.mujoco_scene import MujocoScene, obs_qpos_skip, obs_to_qpos_qvel, root_joint_body

    xml = """<mujoco><asset><mesh name="tet" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/></asset>
      <worldbody><geom type="plane" size="0 0 1"/>
        <body name="torso" pos="0 0 1"><joint name="rootx" type="slide" axis="1 0 0"/>
          <joint name="rootz" type="slide" axis="0 0 1"/><joint name="hinge" type="hinge" axis="0 1 0"/>
          <geom type="box" size=".1 .2 .3"/><geom type="sphere" size=".1" pos="0 0 .4"/>
          <geom type="capsule" size=".05 .2" pos=".3 0 0"/><geom type="cylinder" size=".05 .1" pos="-.3 0 0"/>
          <geom type="ellipsoid" size=".1 .2 .05" pos="0 0 -.4"/><geom type="mesh" mesh="tet" pos="0 .3 0"/>
          <geom type="box" size=".1 .1 .1" group="3"/>
        </body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    s = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        sc = MujocoScene(s, m, "/robot")
        assert set(sc.frames) == {0, 1} and len(sc.meshes) == 7  # the group-3 geom is hidden
        sc.pose(np.array([0.5, 0.1, 0.3]))
        np.testing.assert_allclose(sc.frames[1].position, [0.5, 0, 1.1])
        assert root_joint_body(m) == 1
        ghost = MujocoScene(s, m, "/ghost", opacity=0.3, tint=(255, 0, 0), static=False)
        assert set(ghost.frames) == {1} and len(ghost.meshes) == 6
        # obs = [qpos[1:], qvel] is recognised and inverted (root x from the actual frame)
        qpos, qvel = np.random.default_rng(0).normal(size=(2, 5, 3))
        obs = np.concatenate([qpos[:, 1:], qvel], 1)
        assert obs_qpos_skip(m, 5, obs, qpos, qvel) == 1
        assert obs_qpos_skip(m, 5, obs[:, ::-1], qpos, qvel) is None
        q, v = obs_to_qpos_qvel(obs[2], 1, qpos[2], m.nq)
        np.testing.assert_allclose(q, qpos[2])
        np.testing.assert_allclose(v, qvel[2])
    finally:
        s.stop()


def test_error_chart_caps_a_diverging_baseline():
    import viser

    from viz.panels import add_error_chart

    s = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        h = np.arange(1, 6)
        chart = add_error_chart(s.gui, h, {"learned": 0.1 * h, "persistence": 0.2 * h, "edmdc_rbf": 10.0 ** h}, "e")
        labels = [se["label"] for se in chart.series]
        assert labels[:3] == ["horizon", "learned", "persistence"] and labels[3].startswith("edmdc_rbf (capped at 30")
        assert chart.data[3].max() == pytest.approx(30.0) and chart.scales["y"]["distr"] == 3
    finally:
        s.stop()


@pytest.mark.slow
def test_viewer_errors_equal_evaluate_predictions_on_the_same_window(runs, tmp_path):
    """The viewer's prediction (ghost, curves, error chart) is koopman_tools' learned predictor fed
    the applied actions: its per-step errors on a window are exactly the ones evaluate_predictions
    averages for `kippo inspect`. The saved policy_actions are overwritten with other values, so a
    viewer that still fed them to the model would fail here."""
    import koopman_tools

    model = koopman_tools.load(runs["ip"])
    traj = koopman_tools.collect(model, episodes=4, seed=3, progress=False)
    traj.policy_actions = traj.actions + 5.0  # not what the env executed
    path = traj.save(str(tmp_path / "traj.npz"))
    H = 6
    report, fitted = koopman_tools.evaluate_predictions(model, traj, h_max=H, predictors=("learned",))
    w = report.windows
    v = _viewer(runs["ip"], trajectories=path, baselines=False, horizon=H)
    try:
        v.horizon_slider.value = H
        v.pred_chart.dropdown.value = v.pred_chart.ALL
        e = report.test_episodes[0]
        n_checked = 0
        v.timeline.set_episode(e)
        for t in (0, 5, v.episodes[e].length - 3):  # the last one is cut by the episode's end
            row = int(np.flatnonzero((w.episode == e) & (w.start_step == t))[0])
            v.timeline.set_frame(t)
            _wait_frame(v, e, t)
            with v._render_lock:
                shown = np.asarray(v.pred_chart.handle.data[2])[1:]  # the chart: e(k) of this window, k = 1..
            expected = report.window_errors["learned"][row]
            expected = expected[np.isfinite(expected)]
            assert len(shown) == len(expected) == min(H, v.episodes[e].length - t)
            # the same numbers up to float32 rounding: the network runs in float32, and a batch of
            # one window rounds its matmuls differently from the report's batch of all windows
            np.testing.assert_allclose(shown, expected, rtol=2e-6, atol=1e-9)
            n_checked += 1
        # and the same window through the viewer's data layer, against e(k) of a one-window report
        pred = vdata_predict(v, e, 5, H)
        row = int(np.flatnonzero((w.episode == e) & (w.start_step == 5))[0])
        np.testing.assert_allclose(pred.step_errors, report.window_errors["learned"][row], rtol=2e-6, atol=1e-9)
        # fed the unclipped policy output instead, the numbers would differ far beyond that
        wrong = koopman_tools.make_predictor("learned", model).predict(
            v.episodes[e].states[5:6], traj.policy_actions[traj.episode == e][None, 5:5 + H])
        assert np.abs(np.abs(wrong[0] - v.episodes[e].states[6:6 + H]).mean(-1) - pred.step_errors).max() > 1e-4
        assert n_checked == 3 and not v.errors, v.errors[:1]
    finally:
        v.stop()


def vdata_predict(v, e, t, H):
    from viz import data as vdata
    return vdata.predict_from(v.predictor, v.model, v.episodes[e], t, H)


# ---- a live training: kippo view --follow and the training panel ---------------------------------

LIVE_ITERS, LIVE_LATENT = 40, 8


@pytest.mark.browser
@pytest.mark.slow
def test_follow_a_live_training_in_browser(browser, tmp_path):
    """`kippo train` in the background (a checkpoint every 4 iterations of 64 steps), `--follow`
    attached to it and a Chromium page on it: the page moves on to newer checkpoints without the
    browser reconnecting, the timeline keeps its place, and at the end the training panel's
    eigenvalue plot (in the browser's own plotly data) holds one point per recorded iteration and
    eigenvalue, coloured by iteration."""
    run = tmp_path / "live"
    # the real `kippo train`, held (SIGSTOP) once its first checkpoint lands until the page is up:
    # on a fast machine it would otherwise finish before the viewer attaches
    train = subprocess.Popen(
        [sys.executable, "-m", "kippo.cli", "train", "--env-id", "InvertedPendulum-v4", "--run-dir", str(run),
         "--total-timesteps", str(64 * LIVE_ITERS), "--num-steps", "64", "--num-minibatches", "2",
         "--update-epochs", "1", "--checkpoint-every", "4", "--latent-dim", str(LIVE_LATENT), "--hidden-size", "32",
         "--koopman-lr", "0.005",  # K moves visibly within 40 short iterations
         "--no-progress", "--no-track-tensorboard"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    v = None
    try:
        ckpt = run / "checkpoints" / "latest.pt"
        _wait(lambda: ckpt.exists() or train.poll() is not None, 120, "the training's first checkpoint")
        train.send_signal(signal.SIGSTOP)
        assert train.poll() is None, train.stdout.read()
        v = _viewer(str(run), follow=True, poll=0.25, episodes=1)
        first = int(v.model.ckpt["iteration"])
        assert first < LIVE_ITERS
        page, external = _open(browser, v.url)
        _wait(lambda: v.server.get_clients(), 30, "the browser to connect")
        clients = set(v.server.get_clients())
        _wait_rendered(page, "follow_first.png")

        def shown() -> int:  # the checkpoint iteration the page's Run panel says it shows
            m = re.search(r"iteration (\d+), step", page.locator("body").inner_text())
            return int(m.group(1)) if m else -1

        _wait(lambda: shown() == first, 20, "the page's Run panel")
        v.timeline.set_frame(3)
        place = (v.timeline.episode, v.timeline.frame)
        train.send_signal(signal.SIGCONT)
        _wait(lambda: shown() > first, 90, "the page to show a newer checkpoint")
        assert v.reloads >= 1 and set(v.server.get_clients()) == clients, "the browser was reconnected"
        with v.timeline._lock:  # the follower may reload meanwhile: read the place and the length together
            assert (v.timeline.episode, v.timeline.frame) == (place[0], min(place[1], v.timeline.length - 1))

        assert train.wait(timeout=180) == 0, train.stdout.read()
        _wait(lambda: shown() == LIVE_ITERS, 60, "the page to show the last checkpoint")
        panel = v.panel("Training")
        _wait(lambda: panel.history is not None and len(panel.history) == LIVE_ITERS and panel.drawn is not None
              and panel.drawn.iterations.max() == LIVE_ITERS, 30, "the training panel to draw the last history")
        _wait(lambda: f"{LIVE_ITERS} iterations recorded" in page.locator("body").inner_text(), 20, "the panel's text")
        fig = {t.name: t for t in panel.eig_plot.figure.data}
        eig = fig["eigenvalues"]
        assert len(eig.x) == LIVE_ITERS * LIVE_LATENT
        colors = np.asarray(eig.marker.color)
        assert sorted(set(colors.tolist())) == list(range(1, LIVE_ITERS + 1))
        assert (np.bincount(colors)[1:] == LIVE_LATENT).all()  # every iteration: all its eigenvalues
        # what the browser's plotly holds: the same count
        def counts():  # the browser redraws the figure on its own schedule: wait for the last one
            return page.evaluate(
                "() => [...document.querySelectorAll('.js-plotly-plot')].flatMap(d => (d._fullData || [])"
                ".filter(t => t.name === 'eigenvalues').map(t => t.x.length))")

        _wait(lambda: counts() == [LIVE_ITERS * LIVE_LATENT], 20, "plotly in the page to hold the last history")
        assert counts() == [LIVE_ITERS * LIVE_LATENT], counts()
        # scrubbing moves the ring and the text to that iteration
        panel.slider.value = 10
        _wait(lambda: "iteration **10**" in panel.md.content, 10, "the slider's iteration")
        ring = {t.name: t for t in panel.eig_plot.figure.data}["iteration 10"]
        np.testing.assert_allclose(np.asarray(ring.x), panel.history.eigenvalues[9].real, rtol=1e-6)
        # the picture for docs/screenshots: a taller page, the training panel at the top of the controls
        page.set_viewport_size({"width": 1200, "height": 1150})
        page.get_by_text("iterations recorded").first.evaluate("e => e.scrollIntoView({block: 'start'})")
        page.mouse.wheel(0, -60)  # the folder's title too
        time.sleep(1.5)
        page.screenshot(path=str(ARTIFACTS / "training_panel.png"))
        assert not external, external[:5]
        assert not v.errors, v.errors[0]
        page.close()
    finally:
        if v is not None:
            v.stop()
        if train.poll() is None:
            train.send_signal(signal.SIGCONT)
            train.kill()
            train.wait()


def test_training_panel_figures_from_a_history():
    """The eigenvalue-path figure from a synthetic history: one marker per record and eigenvalue,
    paths that follow an eigenvalue when two magnitudes cross (the file sorts them by magnitude),
    and every k-th record past MAX_POINTS."""
    from kippo.run.latent_history import HistoryWriter, LatentHistory
    from viz import training_plots as tp

    w = HistoryWriter.__new__(HistoryWriter)
    w.run_dir, w.records = "synthetic", []
    for i in range(1, 6):  # two real eigenvalues that cross: 0.5 -> 0.9 and 0.9 -> 0.5
        a = 0.5 + 0.1 * (i - 1)
        w.record({"iteration": i, "global_step": 64 * i, "cte": 0.1 / i, "ewma_return": 10.0 * i},
                 np.diag([a, 1.4 - a]))
    h = LatentHistory.from_records(w.records)
    assert h.eigenvalues.shape == (5, 2) and h.unstable.tolist() == [0] * 5
    paths = tp.track(h.eigenvalues)
    np.testing.assert_allclose(paths[:, 0].real, [0.9, 0.8, 0.7, 0.6, 0.5], atol=1e-6)  # one eigenvalue's path
    fig, drawn = tp.eigenvalue_figure(h, selected=2)
    tr = {t.name: t for t in fig.data}
    assert len(tr["eigenvalues"].x) == 10 and drawn.points == 10 and drawn.stride == 1
    assert np.asarray(tr["eigenvalues"].marker.color).tolist() == [1, 1, 2, 2, 3, 3, 4, 4, 5, 5]
    assert len(tr["iteration 3"].x) == 2
    curves = tp.curves_figure(h, selected=2, checkpoint_iteration=5)
    marks = [t for t in curves.data if t.name == "checkpoint on screen"]
    assert [float(m.x[0]) for m in marks] == [5.0, 5.0]
    idx, stride = tp.drawn_records(1000, 48, selected=7)
    assert stride == 3 and 7 in idx and 999 in idx and len(idx) * 48 <= tp.MAX_POINTS + 2 * 48


@pytest.mark.slow
def test_viewing_never_imports_pykoopman(runs):
    """`kippo view` with its defaults, first frame and the latent-dynamics analysis included,
    imports neither pykoopman (5-20 s of CPU on 2 cores; only --baselines' EDMDc needs it) nor
    python-control, in a fresh interpreter (this test process has imported both long ago). The
    training panel waits for a browser, and then imports plotly."""
    code = f"""
import json, sys, time
from viz.cli import ViewConfig, build_viewer
v = build_viewer(ViewConfig(checkpoint={runs['ip']!r}, port={_free_port()}, episodes=1))
t0 = time.monotonic()
while not v.panel("Latent dynamics").done and time.monotonic() - t0 < 120:
    time.sleep(0.1)
done = v.panel("Latent dynamics").done and v.panel("Training").draws == 0
v.stop()
print(json.dumps({{"done": bool(done), "errors": v.errors,
                  "imported": [m for m in ("pykoopman", "control", "plotly") if m in sys.modules]}}))
"""
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["done"] and not res["errors"], res
    assert res["imported"] == [], res


@pytest.mark.slow
@pytest.mark.parametrize("which", ["ip", "ll", "ip_ppo"])
def test_reload_swaps_the_rollouts_in_place(runs, which):
    """Viewer.reload (what --follow calls) on a MuJoCo, a Box2D and a PPO run: the new episodes
    replace the old in the same server (same scene nodes, same GUI handles), the timeline keeps
    its episode and clamps its frame, and frames of the new rollout render."""
    import koopman_tools

    v = _viewer(runs[which], episodes=1)
    try:
        robot, dropdown = v.robot, v.timeline.ep_dropdown
        v.timeline.set_frame(v.timeline.length - 1)
        _wait_frame(v, 0, v.timeline.length - 1)
        model = koopman_tools.load(runs[which])
        traj = koopman_tools.collect(model, episodes=2, seed=11, progress=False)
        v.reload(model, traj)
        assert v.reloads == 1 and len(v.episodes) == 2 and v.episodes[0].seed == 11
        assert v.robot is robot and v.timeline.ep_dropdown is dropdown and len(dropdown.options) == 2
        assert v.timeline.episode == 0 and v.timeline.frame <= v.timeline.length - 1
        last = v.episodes[1].length - 1
        v.timeline.set_episode(1)
        v.timeline.set_frame(last)
        _wait_frame(v, 1, last)
        if v.frames is not None:
            _wait(lambda: v.frames.ready(1), 60, "the new rollout's Box2D frames")
            _wait(lambda: v._image_key == (1, last), 10, "the frame image (redrawn when the replay is ready)")
        if v.latent_view is not None:
            np.testing.assert_allclose(v.latent_view.marker.position,
                                       v.latent_view.to_scene(v.episodes[1].latents)[last], atol=1e-6)
        assert not v.errors, v.errors[0]
    finally:
        v.stop()


# ---- the viewer from parts: the scene picked by kind, the panels (prediction first) ----------------

def test_the_scene_kind_is_picked_by_the_env():
    """One place picks the scene: MuJoCo bodies for a MuJoCo env with recorded qpos (not without:
    a saved rollout may lack it), Box2D frames for a Box2D env, none for anything else."""
    from kippo.envs import make_raw_env
    from viz.scenes import Box2DFrames, NoScene, scene_class
    from viz.scenes.mujoco import MujocoBodies

    for env_id, has_qpos, expected in (("InvertedPendulum-v4", True, MujocoBodies), ("InvertedPendulum-v4", False, NoScene),
                                       ("LunarLanderContinuous-v3", True, Box2DFrames),
                                       ("kippo/LinearSystem-v0", True, NoScene)):
        env = make_raw_env(env_id)
        try:
            assert scene_class(env, has_qpos) is expected, (env_id, has_qpos)
        finally:
            env.close()
    assert [c.kind for c in (MujocoBodies, Box2DFrames, NoScene)] == ["mujoco", "frames", "none"]


@pytest.mark.slow
def test_an_env_without_a_scene_and_one_more_panel(tmp_path, monkeypatch):
    """kippo/LinearSystem-v0 (neither MuJoCo nor Box2D): the viewer is its parts, the scene of
    kind none first, then PANELS in order; a panel added to PANELS (here one that records what it
    is told) is built, rendered with each frame's prediction, reloaded and stopped like the rest.
    The prediction is the learned predictor's; a baseline through the same protocol has no
    latents and starts at x_0."""
    import koopman_tools
    import viz.app
    from viz import data as vdata
    from viz.panels import PANELS, Panel, PredictionPanel
    from viz.scenes import NoScene

    class Recorder(Panel):
        title = "Recorder"

        def __init__(self, viewer):
            super().__init__(viewer)
            self.calls = []

        def render(self, episode, frame, prediction):
            self.calls.append(("render", episode, frame, prediction))

        def reload(self):
            self.calls.append(("reload",))

        def stop(self):
            self.calls.append(("stop",))

    monkeypatch.setattr(viz.app, "PANELS", PANELS + (Recorder,))
    run = _train(tmp_path / "lin", "kippo/LinearSystem-v0")
    v = _viewer(run, episodes=1, baselines=False, horizon=4)
    try:
        rec = v.panel("Recorder")
        assert v.kind == "none" and isinstance(v.scene, NoScene) and v.robot is None and v.frames is None
        assert v.ghost is None and v.parts == [v.scene, *v.panels] and v.panels[0] is v.prediction
        assert isinstance(v.prediction, PredictionPanel) and v.latent_view is not None and v.has_latent
        _wait_frame(v, 0, 0)
        v.timeline.set_frame(2)
        _wait_frame(v, 0, 2)
        with v._render_lock:
            _, e, t, pred = rec.calls[-1]
            shown = np.asarray(v.pred_chart.handle.data[2])
        expected = vdata.predict_from(v.predictor, v.model, v.episodes[0], 2, 4)
        assert (e, t) == (0, 2) and pred.latents is not None
        np.testing.assert_array_equal(pred.pred_raw, expected.pred_raw)
        assert v.pred_chart.selected == 0  # the chart: obs[0] predicted from this frame
        np.testing.assert_allclose(shown, pred.pred_raw[:, 0], rtol=1e-6)
        np.testing.assert_allclose(v.latent_view.marker.position, v.latent_view.to_scene(v.episodes[0].latents)[2],
                                   atol=1e-6)
        dmdc = koopman_tools.make_predictor("dmdc").fit(v.traj, [0])
        base = vdata.predict_from(dmdc, v.model, v.episodes[0], 2, 4)
        assert base.latents is None and np.array_equal(base.pred_norm[0], v.episodes[0].states[2])
        v.reload(koopman_tools.load(run), koopman_tools.collect(koopman_tools.load(run), episodes=2, seed=5,
                                                                progress=False))
        assert ("reload",) in rec.calls and len(v.episodes) == 2
        assert not v.errors, v.errors[0]
    finally:
        v.stop()
    assert rec.calls[-1] == ("stop",)
