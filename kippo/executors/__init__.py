"""Where trainings run when they do not run in the calling process.

- `supervisor`     worker processes, one pipe each: their messages, their deaths, Ctrl-C and errors
- `train_workers`  `kippo train --seeds ... --workers N`: the seeds over forked workers, in step
- `jobs`           an experiment's batches split over N jobs, and the report when jobs fail
- `local`          those jobs on local processes (`kippo compare / ablate / grid --jobs N`)
- `ray_cluster`    those jobs as Ray tasks on an existing cluster (`--address`)

Two layers (tests/test_layout.py): `supervisor` and `train_workers` sit below kippo.training, which
calls train_workers and hands it the loop (kippo.training.loop.train_group), so neither imports the
training; `jobs`, `local` and `ray_cluster` run kippo.experiments.runner's batches and sit beside
the experiments, which call them (kippo.experiments.reporter).
"""
