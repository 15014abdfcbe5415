"""`kippo view CHECKPOINT_OR_RUN_DIR`: roll out a checkpoint (or load saved trajectories) and
watch it in the browser. kippo/cli.py dispatches `kippo view` here through the `kippo.commands`
entry point (view_main); COMMANDS maps the same function by name."""

from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass
from typing import Annotated, Optional

import tyro

from kippo.config import check_seed
from kippo.errors import CheckpointError, ConfigError, EnvError
from kippo.agent.evaluate import EVAL_SEED
from viz.net import exposure_warning, free_port, listen_urls


@dataclass
class ViewConfig:
    """Watch a checkpoint's rollouts, predictions and latent dynamics in the browser (viser)."""

    checkpoint: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="CHECKPOINT_OR_RUN_DIR")]
    """checkpoint file or kippo run directory"""
    episodes: int = 3
    """episodes to roll out (ignored with --trajectories)"""
    port: int = 8080
    """port to serve on; the next free one is used if it is busy"""
    host: str = "127.0.0.1"
    """address to bind (0.0.0.0 makes the viewer reachable from other machines)"""
    trajectories: Optional[str] = None
    """a saved koopman_tools Trajectories .npz to show instead of new rollouts"""
    seed: int = EVAL_SEED
    """seed of the first rollout episode (episode i resets with seed + i; `kippo eval`'s default)"""
    stochastic: bool = False
    """sample actions instead of taking the policy's mean"""
    horizon: Optional[int] = None
    """prediction horizon H shown from each frame (default: max(10, 4 x the training horizon))"""
    follow: bool = False
    """keep watching a run still training: reload at each newer checkpoint (waits for the first)"""
    poll: float = 1.0
    """seconds between two looks at the checkpoint with --follow"""
    center_agent: bool = True
    """keep a locomotion agent centred (the scene moves under the camera)"""
    baselines: bool = False
    """also fit EDMDc (RBF) for error vs horizon (imports pykoopman, 5-20 s of CPU); DMDc is always shown"""
    env_map: bool = False
    """image-based (HDRI) lighting: softer, but ~10 s more to the first frame without a GPU"""
    allow_env_module: tuple[str, ...] = ()
    """Python modules the checkpoint's env id may import (`mod:Env-v0` imports `mod`, i.e. runs
    its code; refused unless named here)"""


def build_viewer(cfg: ViewConfig):
    """Validate the input, load and roll out, then start the server (in that order: bad input
    fails before any port is opened). Returns a started viz.app.Viewer."""
    # deferred, as every viz import here: torch, viser and koopman_tools (seconds) wait until a view runs,
    # so `kippo view --help` answers at once and view() times them as its "imports" stage
    from viz import data as vdata  # lazy: torch, viser, koopman_tools (seconds) load when a view runs, not for --help

    if cfg.horizon is not None and cfg.horizon < 1:
        raise vdata.ViewError(f"--horizon {cfg.horizon}: must be >= 1")
    if not 1 <= cfg.port <= 65535:
        raise vdata.ViewError(f"--port {cfg.port}: must be in 1..65535")
    if cfg.follow and cfg.trajectories is not None:
        raise vdata.ViewError("--follow rolls out each newer checkpoint; it cannot show saved --trajectories")
    if cfg.follow and not cfg.poll > 0:
        raise vdata.ViewError(f"--poll {cfg.poll}: must be > 0 seconds")
    check_seed(cfg.seed)
    port = free_port(cfg.host, cfg.port)  # ViewError when the host is not this machine's or no port is free
    path = cfg.checkpoint
    if cfg.follow and os.path.isdir(path) and os.path.exists(os.path.join(path, "config.json")):
        from viz.follow import wait_for_checkpoint  # deferred (see above)
        path = wait_for_checkpoint(path, cfg.poll)  # a run started moments ago
    stages = {}
    t = time.monotonic()
    model = vdata.load_model(path, cfg.allow_env_module)  # CheckpointError for a bad checkpoint
    stages["load"], t = time.monotonic() - t, time.monotonic()
    rollout = lambda m: vdata.get_trajectories(m, cfg.episodes, cfg.seed, None, deterministic=not cfg.stochastic)
    traj = (vdata.get_trajectories(model, cfg.episodes, cfg.seed, cfg.trajectories) if cfg.trajectories is not None
            else rollout(model))
    stages["rollout"], t = time.monotonic() - t, time.monotonic()
    from viz.app import Viewer  # deferred (see above)
    viewer = Viewer(model, traj, host=cfg.host, port=port, horizon=cfg.horizon, center_agent=cfg.center_agent,
                    baseline=cfg.baselines, env_map=cfg.env_map)
    stages["scene"], t = time.monotonic() - t, time.monotonic()
    viewer.start()  # draws the first frame (server side) before it returns
    stages["first frame"] = time.monotonic() - t
    viewer.stage_times = stages
    if cfg.follow:
        from viz.follow import CheckpointFollower  # deferred (see above)
        follower = CheckpointFollower(viewer, path, rollout, interval=cfg.poll,
                                      allow_env_module=cfg.allow_env_module).start()
        viewer.on_stop.append(follower.stop)
        viewer.follower = follower
    return viewer


def view(argv: list[str]) -> int:
    t0 = time.monotonic()
    cfg = tyro.cli(ViewConfig, args=argv, prog="kippo view")
    # deferred like build_viewer's: kippo.checkpoint and kippo.envs import torch and gymnasium, viz.data koopman_tools
    from viz.data import ViewError  # lazy: torch, viser, koopman_tools (seconds) load when a view runs, not for --help

    try:
        import viz.app  # noqa: F401 - timed as its own stage (viser, torch, gymnasium, koopman_tools)
        t_imports = time.monotonic() - t0
        viewer = build_viewer(cfg)
    except (CheckpointError, ViewError, EnvError, ConfigError) as e:
        print(f"kippo view: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # during the rollout
        return 130
    try:  # from here a Ctrl-C, however early, stops the server cleanly (exit status 0)
        moved = f" (port {cfg.port} was busy)" if viewer.port != cfg.port else ""
        n = len(viewer.episodes)
        stages = {"imports": t_imports, **viewer.stage_times}
        print(f"kippo view: {viewer.model.env_id}, {n} episode{'s' * (n != 1)}, ready in "
              f"{time.monotonic() - t0:.1f} s (" + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()) + ")",
              flush=True)
        warning = exposure_warning(cfg.host, viewer.port)
        if warning:
            print(f"kippo view: warning: {warning}", file=sys.stderr, flush=True)
        urls = listen_urls(cfg.host, viewer.port)
        print(f"kippo view: open {urls[0]}{moved}  (Ctrl+C to stop)", flush=True)
        if len(urls) > 1:
            print(f"kippo view: listening on {cfg.host or 'every interface'}: {'  '.join(urls)}", flush=True)
        viewer.wait()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0


def view_main(argv: list[str]) -> int:
    """`kippo view` as a command (the `kippo.commands` entry point, pyproject.toml: view =
    "viz.cli:view_main"): view(), then the end of the process. When Ctrl-C stops the viewer a
    panel may still be computing in native code (a baseline fit in torch releases the GIL), and
    Python's teardown under a running native thread aborts the process ("terminate called
    without an active exception", status -6). So, with such a thread still alive after the
    viewer stopped, the command flushes its output and ends at once (os._exit): nothing is left
    to save. In-process callers (notebooks, tests) call view() and keep their interpreter."""
    code = view(argv)
    if any(t.is_alive() and t.name.startswith("kippo-view") for t in threading.enumerate()):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code

COMMANDS = {"view": view}
