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


# ---- markers: `uv run pytest -m "not slow"` is the quick subset; .ci/run runs everything -------
# Each test carries its own marks (decorators): slow (it trains for more than a few seconds, or
# is one of the below), browser (drives Chromium), notebook (executes a notebook), ray (starts a
# local Ray). The hook below only checks them: a test using the browser fixture must say so.


def pytest_configure(config):
    for name, what in (("slow", "takes more than a few seconds (deselect with -m 'not slow')"),
                       ("browser", "drives a headless Chromium"), ("notebook", "executes a notebook"),
                       ("ray", "starts a local Ray")):
        config.addinivalue_line("markers", f"{name}: {what}")


def pytest_collection_modifyitems(config, items):
    for item in items:
        marks = {m.name for m in item.iter_markers()}
        if "browser" in getattr(item, "fixturenames", ()) and "browser" not in marks:
            raise pytest.UsageError(f"{item.nodeid} uses the browser fixture: mark it @pytest.mark.browser "
                                    "and @pytest.mark.slow")
        unmarked_slow = {"browser", "notebook", "ray"} & marks
        if unmarked_slow and "slow" not in marks:
            raise pytest.UsageError(f"{item.nodeid} is marked {sorted(unmarked_slow)}: mark it @pytest.mark.slow too")
