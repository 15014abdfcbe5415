"""kippo's checkpoints, the contract between the trainer, koopman_tools and viz. The format is
documented in kippo.checkpoint.format; this package's API is collected here for readers."""

from kippo.checkpoint.format import (
                                     CHECKPOINT_NAME,
                                     FORMAT,
                                     FORMAT_VERSION,
                                     RESUME_ONLY,
                                     export,
                                     is_export,
                                     now,
                                     versions,
)
from kippo.checkpoint.io import load, save
from kippo.checkpoint.models import build_models, denormalize_observation, make_env, normalize_observation
from kippo.checkpoint.paths import checkpoint_path, remove_orphan_temps, resolve_path, resume_target, run_dir_of
from kippo.checkpoint.snapshot import restore, snapshot, snapshot_config
from kippo.checkpoint.validate import MAX_PARAMS, check_env_ids, validate
from kippo.errors import CheckpointError, DiskFullError

__all__ = ["CHECKPOINT_NAME", "FORMAT", "FORMAT_VERSION", "MAX_PARAMS", "RESUME_ONLY", "CheckpointError",
           "DiskFullError", "build_models", "check_env_ids", "checkpoint_path",
           "denormalize_observation", "export", "is_export", "load", "make_env", "normalize_observation", "now",
           "remove_orphan_temps", "resolve_path", "restore", "resume_target", "run_dir_of", "save", "snapshot",
           "snapshot_config", "validate", "versions"]
