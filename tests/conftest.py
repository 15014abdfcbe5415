import os
import warnings

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
warnings.filterwarnings("ignore", category=DeprecationWarning)

from kippo.config import TrainConfig  # noqa: E402


def tiny_config(tmp_path, **kw) -> TrainConfig:
    """A few small iterations: enough to exercise every code path in seconds."""
    base = dict(env_id="InvertedPendulum-v4", algo="kippo", total_timesteps=128, num_steps=64,
                num_minibatches=4, update_epochs=2, progress=False, track_tensorboard=False,
                run_dir=str(tmp_path / "run"), hidden_size=32)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture
def tiny(tmp_path):
    return lambda **kw: tiny_config(tmp_path, **kw)
