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
# browser: drives Chromium; notebook: executes a notebook; ray: starts a local Ray; slow: any of
# those, or a test that trains for more than a few seconds. The lists name tests by their
# function name (parametrised cases share it).
SLOW = {
    "test_short_kippo_run_on_each_environment", "test_batched_and_split_seeds_equal_separate_runs_bit_for_bit",
    "test_interrupt_then_resume_equals_uninterrupted", "test_target_kl_stops_the_epochs_as_cleanrl",
    "test_kippo_learns_the_linear_system", "test_tiny_compare_writes_table_and_plot_and_a_rerun_trains_nothing",
    "test_an_interrupted_batch_resumes_and_a_changed_plan_is_refused",
    "test_jobs_split_the_seeds_over_processes_with_the_same_numbers",
    "test_ppo_checkpoint_plays_without_latent_parts", "test_hopper_centred_and_ghost",
    "test_saved_trajectories_and_analysis_panels", "test_bad_input_fails_before_any_server",
    "test_viewer_errors_equal_evaluate_predictions_on_the_same_window",
    # tests/test_faults.py: real `kippo train` processes killed, interrupted, filled up, doubled
    "test_sigkill_at_random_moments_leaves_a_checkpoint_that_loads_and_resumes_bit_identically",
    "test_sigint_then_resume_equals_uninterrupted_and_the_summary_is_the_checkpoints",
    "test_full_disk_is_one_line_and_keeps_the_previous_checkpoint",
    "test_two_trainers_started_at_once_on_one_run_directory_one_is_refused",
}
RAY = {"test_tiny_sweep_on_local_ray_then_a_rerun_skips_both_trials",
       "test_a_ray_worker_that_dies_is_recorded_as_failed_and_the_sweep_goes_on"}


def pytest_configure(config):
    for name, what in (("slow", "takes more than a few seconds (deselect with -m 'not slow')"),
                       ("browser", "drives a headless Chromium"), ("notebook", "executes a notebook"),
                       ("ray", "starts a local Ray")):
        config.addinivalue_line("markers", f"{name}: {what}")


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = item.originalname if hasattr(item, "originalname") else item.name
        marks = set()
        if "browser" in getattr(item, "fixturenames", ()):
            marks.add("browser")
        if item.module.__name__.endswith("test_notebooks") and name.endswith("_runs") or "notebook_runs" in name:
            marks.add("notebook")
        if name in RAY:
            marks.add("ray")
        if marks or name in SLOW or "runs" in getattr(item, "fixturenames", ()):
            marks.add("slow")
        for m in marks:
            item.add_marker(getattr(pytest.mark, m))
