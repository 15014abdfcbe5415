"""Where trainings run when they do not run in the calling process.

- `supervisor`     worker processes, one pipe each: their messages, their deaths, Ctrl-C and errors
- `train_workers`  `kippo train --seeds ... --workers N`: the seeds over forked workers, in step
- `jobs`           an experiment's batches split over N jobs, and the report when jobs fail
- `local`          those jobs on local processes (`kippo compare / ablate / grid --jobs N`)
- `ray_cluster`    those jobs as Ray tasks on an existing cluster (`--address`)

Imports flow one way: kippo.trainer and kippo.experiments.runner <- executors <- the callers
(kippo.experiments.reporter; kippo.trainer.train's one call site imports train_workers inside the
function, until that dispatch moves above both).
"""
