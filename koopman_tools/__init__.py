"""koopman_tools: audit the latent dynamics of kippo checkpoints (spectrum, multi-step
prediction against DMDc/EDMDc baselines, latent LQR) with functions a notebook, the CLI
(`kippo inspect`) and the viewer share. Imports flow viz -> koopman_tools -> kippo."""

from koopman_tools.baselines import BASELINES, fit_baseline, fit_baselines, make_baseline
from koopman_tools.control import (BaselineLQRController, LatentLQRController, NotStabilisableError, controllability, lqr,
                                   run_controller)
from koopman_tools.loading import LoadedModel, NoLatentModelError, load
from koopman_tools.prediction import evaluate_predictions, make_windows, plot_errors, split_episodes
from koopman_tools.report import inspect
from koopman_tools.spectrum import Spectrum, plot_spectrum, spectrum
from koopman_tools.trajectories import Trajectories, collect, latent_pca

__all__ = [
    "BASELINES", "BaselineLQRController", "LatentLQRController", "LoadedModel", "NoLatentModelError", "NotStabilisableError", "Spectrum",
    "Trajectories", "collect", "controllability", "evaluate_predictions", "fit_baseline", "fit_baselines", "inspect",
    "latent_pca", "load", "lqr", "make_baseline", "make_windows", "plot_errors", "plot_spectrum", "run_controller",
    "spectrum", "split_episodes",
]
