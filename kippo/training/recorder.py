"""RunRecorder: everything a training writes, and when, so that the loop is only the algorithm.

It owns each trial's config.json, its writers (metrics.csv, TensorBoard, W&B), its latent history
(latent_history.npz), the progress bar, the snapshot of the last completed iteration and the
checkpoints made from it: every --checkpoint-every iterations, at the end, on Ctrl-C and on a
divergence. A context manager, so that every way out of the loop is handled in one place:

- the loop ends: the last checkpoint is written at the last iteration; `results()` closes the
  writers with the run's summary;
- Ctrl-C: the last completed iteration is saved (a resume continues exactly) and the training
  ends as interrupted (`results()` still reports it);
- a divergence (a NaN loss): that iteration is dropped, the last completed one saved, and the
  error raised again saying what was kept;
- any other error: the logs close without a summary (a W&B run as failed), the error goes on.

It lives in kippo.training, not kippo.run, because it snapshots the TrainState through
kippo.checkpoint, which sits above kippo.run (tests/test_layout.py).
"""

from __future__ import annotations

import os
import time
from typing import Optional

from kippo import checkpoint as ckpt_mod
from kippo.algo.state import TrainState
from kippo.errors import DivergenceError
from kippo.run import tracking
from kippo.run.atomic import write_json
from kippo.run.latent_history import HistoryWriter
from kippo.run.logs import RunWriter
from kippo.run.procs import memory_mb
from kippo.run.progress import Progress
from kippo.run.results import TrialResult


class RunRecorder:
    def __init__(self, state: TrainState):
        self.state = state
        self.history: list[list[dict]] = [[] for _ in state.run_dirs]
        self.completed = 0  # iterations completed in this process
        self.interrupted = False
        self.snapshots: Optional[list[dict]] = None  # of the last completed iteration
        self.snap_cte: list = []  # the CTE of the iteration the snapshots hold (the summary's)

    def __enter__(self) -> "RunRecorder":
        state, cfg = self.state, self.state.cfg
        configs = [ckpt_mod.snapshot_config(state, s) for s in range(state.S)]
        for d, c in zip(state.run_dirs, configs):
            os.makedirs(os.path.join(d, "checkpoints"), exist_ok=True)
            write_json(os.path.join(d, "config.json"), c)
        self.writers = [RunWriter(d, cfg.track_tensorboard, resume_iteration=state.iteration,
                                  wandb=tracking.start(cfg, d, c, resumed=state.iteration > 0) if cfg.track else None)
                        for d, c in zip(state.run_dirs, configs)]
        self.latent = [HistoryWriter(d, resume_iteration=state.iteration) for d in state.run_dirs]
        if state.iteration > 0:  # resumed: the checkpoint it came from is the last completed iteration
            self.snapshots = [ckpt_mod.snapshot(state, s) for s in range(state.S)]
        self.snap_cte = list(state.last_cte)
        self.progress = Progress(cfg, state.S, state.iteration) if cfg.progress else None
        return self

    def record(self, rows: list[dict], episodes: list[list[tuple]]) -> None:
        """One completed iteration: its rows (+ K's spectrum) logged, its snapshot taken, saved
        when due, the progress bar moved."""
        state, cfg = self.state, self.state.cfg
        Ks = state.km.K.detach().cpu().numpy() if state.km is not None else [None] * state.S
        for s, row in enumerate(rows):
            row.update(self.latent[s].record(row, Ks[s]))  # + spectral_radius, unstable_eigenvalues (TensorBoard)
            self.history[s].append(row)
            self.writers[s].write(row, episodes[s])
        self.snapshots = [ckpt_mod.snapshot(state, s) for s in range(state.S)]
        self.snap_cte = list(state.last_cte)
        if state.iteration % cfg.checkpoint_every == 0 or state.iteration == cfg.num_iterations:
            self.save()
        self.completed += 1
        if self.progress is not None:
            self.progress.update(state.global_step, rows)

    def save(self) -> None:
        """Each trial's latent history up to the snapshot's iteration, then its checkpoint: a reader
        that sees a new checkpoint finds the history already reaching it."""
        for s, d in enumerate(self.state.run_dirs):
            self.latent[s].save(self.snapshots[s]["iteration"])
            ckpt_mod.save(self.snapshots[s], ckpt_mod.checkpoint_path(d))

    def __exit__(self, kind, exc, tb) -> bool:
        if self.progress is not None:
            self.progress.close()
        if kind is None:
            return False
        if issubclass(kind, (KeyboardInterrupt, DivergenceError)) and self.snapshots is not None:
            self.save()  # the last completed iteration: resumes exactly
        if issubclass(kind, KeyboardInterrupt):
            self.interrupted = True
            return True  # the training ends here; results() reports it
        for w in self.writers:  # an error: the logs end without a summary (a W&B run as failed)
            w.close()
        if issubclass(kind, DivergenceError):
            kept = ("the checkpoint of the last completed iteration is kept" if self.snapshots is not None
                    else "no iteration had completed, so there is no checkpoint")
            raise DivergenceError(f"{exc}; {kept}. Lower --learning-rate or the loss weights and retry.") from None
        return False

    def results(self) -> list[TrialResult]:
        """One TrialResult per trial, every number from the last completed iteration (what the
        checkpoint holds), never from an iteration a Ctrl-C cut short; the writers closed with
        the run's summary (W&B: its final summary)."""
        state, snaps = self.state, self.snapshots
        wall = time.time() - state.t_start
        sps = self.completed * state.cfg.num_steps * state.S / wall if wall > 0 else float("nan")
        mem = memory_mb()
        out = [TrialResult(memory_mb=mem, seed=state.seeds[s], run_dir=d, checkpoint=ckpt_mod.checkpoint_path(d),
                           global_step=snaps[s]["global_step"] if snaps else 0,
                           final_ewma=snaps[s]["train_state"]["ewma"] if snaps else None,
                           cte=self.snap_cte[s], episodes=snaps[s]["train_state"]["episodes"] if snaps else 0,
                           wall_s=wall, sps=sps, interrupted=self.interrupted, history=self.history[s])
               for s, d in enumerate(state.run_dirs)]
        for w, r in zip(self.writers, out):
            w.close(r)
        return out
