"""Weights & Biases (`--track`), as CleanRL's `--track`: one W&B run per trial (seed), holding the
run's config, the same scalars as TensorBoard (kippo.run.logs.TB_TAGS: CleanRL's tags plus
koopman/*), every episode, and the final summary the trainer prints.

RunWriter logs here directly, the scalars it gives TensorBoard, rather than through CleanRL's
`wandb.init(sync_tensorboard=True)`: that patches TensorBoard's writer process-wide for one
global run, where a process trains several seeds at once (a W&B run each), and it needs
--track-tensorboard. `global_step` is logged in every row and declared the
runs' x-axis (`define_metric`), not passed as W&B's own `step=`: that one must only grow, so a
resumed run, which redoes the iterations after its checkpoint, would have them dropped.

A W&B run's id is kept in its run directory (WANDB_ID_FILE), so a run resumed with --track
continues its W&B run (`resume="allow"`). W&B's local files go to <run_dir>/wandb unless
WANDB_DIR says otherwise (offline: `wandb sync <run_dir>/wandb/offline-run-*` uploads them later).

Nothing of wandb is imported without --track: `import wandb` is in the functions below only.
"""

from __future__ import annotations

import math
import os
import re
import secrets
import string
from typing import Optional

from kippo.config import TrainConfig
from kippo.errors import ConfigError, first_line
from kippo.run.atomic import write_text
from kippo.run.results import TrialResult

WANDB_ID_FILE = "wandb_id.txt"
MIN_WANDB = (0, 19, 10)  # reinit="create_new": several W&B runs at once in one process (one per batched seed)
EPISODE_TAGS = ("charts/episodic_return", "charts/episodic_length")  # TensorBoard's, at the episode's step
# the run's summary: TrialResult's fields (the table `kippo train` prints, and the checkpoint's path)
SUMMARY = {"final/global_step": "global_step", "final/episodes": "episodes", "final/ewma_return": "final_ewma",
           "final/cte": "cte", "final/sps": "sps", "final/wall_s": "wall_s", "final/checkpoint": "checkpoint",
           "final/interrupted": "interrupted"}


def check(track: bool) -> None:
    """With --track, before any work: wandb is installed (new enough), and wandb.init will not
    stop at a login prompt or fail for want of a key (offline and disabled modes need none)."""
    if not track:
        return
    try:
        import wandb  # lazy: only with --track (without it nothing of wandb is imported)
    except ImportError:
        raise ConfigError("--track: wandb is not installed; install it (`uv sync`, or `pip install 'wandb>=0.19.10'`) "
                          "or leave out --track") from None
    have = _version(wandb.__version__)
    if have < MIN_WANDB:
        raise ConfigError(f"--track: wandb {'.'.join(map(str, have))} is too old; kippo needs wandb >= "
                          f"{'.'.join(map(str, MIN_WANDB))} (one W&B run per seed in one process): "
                          "`pip install -U wandb`")
    mode, has_key = _mode_and_credentials()
    if mode not in ("offline", "dryrun", "disabled") and not has_key:
        raise ConfigError("--track: no W&B API key found (WANDB_API_KEY, ~/.netrc) and W&B is not in offline mode; "
                          "run `wandb login` (or set WANDB_API_KEY), or set WANDB_MODE=offline to log locally "
                          "and `wandb sync` the runs later")


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", text)[:3])


def _mode_and_credentials() -> tuple[str, bool]:
    """W&B's mode and whether it has credentials, as wandb.init will resolve them (environment,
    settings files, .netrc), read without logging in (wandb.login prints and writes settings).
    Through wandb internals: where they moved, ("unknown", True), and wandb.init says it."""
    if os.environ.get("WANDB_API_KEY") or os.environ.get("WANDB_IDENTITY_TOKEN_FILE"):
        return os.environ.get("WANDB_MODE", "online"), True
    try:
        from wandb.sdk import wandb_setup  # lazy: with --track only; the settings wandb.init reads (no service starts)
        from wandb.sdk.lib import wbauth  # lazy: with --track only; reads .netrc
        settings = wandb_setup.singleton().settings
        return settings.mode, bool(settings.api_key or wbauth.read_netrc_auth(host=settings.base_url))
    except (ImportError, AttributeError, TypeError):
        return "unknown", True


def run_name(run_dir: str) -> str:
    """The run directory's name (`<env>__<algo>__s<seed>__<time>`, as CleanRL names its runs); a
    seed's directory of a batch (`.../<env>/<label>/s<seed>` in an experiment) with its parents'."""
    parts = os.path.normpath(os.path.abspath(run_dir)).split(os.sep)
    if re.fullmatch(r"s\d+", parts[-1]):
        return "__".join(p for p in parts[-3:] if p)
    return parts[-1]


class WandbRun:
    """One trial's W&B run: opened by `start`, fed by RunWriter row by row, closed with the
    trial's final summary (or as failed when an error ended the training)."""

    def __init__(self, run):
        self.run = run

    def log(self, scalars: dict, episodes: list[tuple[int, float, int]], global_step: int) -> None:
        """An iteration: its episodes (each at its own step, as TensorBoard), then its scalars."""
        for step, ret, length in episodes:
            self.run.log({"global_step": step, EPISODE_TAGS[0]: ret, EPISODE_TAGS[1]: length})
        self.run.log({"global_step": global_step, **scalars})

    def finish(self, result: Optional[TrialResult] = None) -> None:
        """The final summary (None: the training failed; the run ends with exit code 1)."""
        if result is not None:
            self.run.summary.update({key: _summary_value(getattr(result, f)) for key, f in SUMMARY.items()})
        self.run.finish(exit_code=0 if result is not None else 1)


def _summary_value(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None  # no episode yet, no CTE (PPO): W&B's JSON has no NaN
    if isinstance(v, str) and os.path.exists(v):
        return os.path.abspath(v)
    return v


def start(cfg: TrainConfig, run_dir: str, config: dict, resumed: bool) -> WandbRun:
    """Open trial `run_dir`'s W&B run (`config`: the run's config, as config.json), continuing the
    W&B run of a resumed training."""
    import wandb  # lazy: only with --track (check() has told a missing wandb before any work)
    try:
        run = wandb.init(
            project=cfg.wandb_project_name, entity=cfg.wandb_entity, group=cfg.wandb_group,
            tags=list(cfg.wandb_tags), name=run_name(run_dir), id=_run_id(run_dir, resumed), resume="allow",
            config=config, allow_val_change=resumed,  # a resume may extend --total-timesteps
            dir=None if os.environ.get("WANDB_DIR") else run_dir, reinit="create_new",
            # the progress bar's redraws are no log; with several seeds in a process, each run would hold them all
            settings=wandb.Settings(console="off"))
    except wandb.errors.Error as e:  # no network, a rejected key, an unknown entity: one line, not W&B's trace
        raise ConfigError(f"--track: wandb.init failed for {run_dir!r} ({first_line(e, 300)}); check the login "
                          "and the network, or set WANDB_MODE=offline and `wandb sync` later") from None
    run.define_metric("global_step")
    run.define_metric("*", step_metric="global_step")
    return WandbRun(run)


def _run_id(run_dir: str, resumed: bool) -> str:
    """The W&B run id kept in the run directory: a resumed run's again, else a new one (8 random
    characters of [a-z0-9], as W&B makes its ids)."""
    path = os.path.join(run_dir, WANDB_ID_FILE)
    if resumed and os.path.exists(path):
        with open(path) as f:
            kept = f.read().strip()
        if kept:
            return kept
    new = "".join(secrets.choice(string.ascii_lowercase + string.digits) for _ in range(8))
    write_text(path, new + "\n")
    return new
