"""`kippo view CHECKPOINT_OR_RUN_DIR`: roll out a checkpoint (or load saved trajectories) and
watch it in the browser. kippo/cli.py dispatches `kippo view` here through the `kippo.commands`
entry point (view_main); COMMANDS maps the same function by name."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Annotated, Optional

import tyro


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
    seed: int = 0
    """seed of the first rollout episode (episode i resets with seed + i)"""
    stochastic: bool = False
    """sample actions instead of taking the policy's mean"""
    horizon: Optional[int] = None
    """prediction horizon H shown from each frame (default: max(10, 4 x the training horizon))"""
    follow: bool = True
    """keep a locomotion agent centred (the scene moves under the camera)"""
    baselines: bool = True
    """fit the EDMDc baseline for the error-vs-horizon panel"""
    env_map: bool = False
    """image-based (HDRI) lighting: softer shading, but ~10 s more before the first frame in a
    browser without GPU acceleration"""


def build_viewer(cfg: ViewConfig):
    """Validate the input, load and roll out, then start the server (in that order: bad input
    fails before any port is opened). Returns a started viz.app.Viewer."""
    from viz import data as vdata

    model = vdata.load_model(cfg.checkpoint)  # CheckpointError for a missing / non-kippo path
    if cfg.horizon is not None and cfg.horizon < 1:
        raise vdata.ViewError(f"--horizon {cfg.horizon}: must be >= 1")
    if not 1 <= cfg.port <= 65535:
        raise vdata.ViewError(f"--port {cfg.port}: must be in 1..65535")
    traj = vdata.get_trajectories(model, cfg.episodes, cfg.seed, cfg.trajectories, deterministic=not cfg.stochastic)
    from viz.app import Viewer
    return Viewer(model, traj, host=cfg.host, port=cfg.port, horizon=cfg.horizon, follow=cfg.follow,
                  baseline=cfg.baselines, env_map=cfg.env_map).start()


def view(argv: list[str]) -> int:
    t0 = time.monotonic()
    cfg = tyro.cli(ViewConfig, args=argv, prog="kippo view")
    from kippo.checkpoint import CheckpointError
    from kippo.envs import EnvError
    from viz.data import ViewError

    try:
        viewer = build_viewer(cfg)
    except (CheckpointError, ViewError, EnvError) as e:
        print(f"kippo view: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # during the rollout
        return 130
    moved = f" (port {cfg.port} was busy)" if viewer.port != cfg.port else ""
    n = len(viewer.episodes)
    print(f"kippo view: {viewer.model.env_id}, {n} episode{'s' * (n != 1)}, ready in "
          f"{time.monotonic() - t0:.1f} s", flush=True)
    print(f"kippo view: open {viewer.url}{moved}  (Ctrl+C to stop)", flush=True)
    try:
        viewer.wait()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0


view_main = view  # the `kippo.commands` entry point (pyproject.toml: view = "viz.cli:view_main")
COMMANDS = {"view": view}
