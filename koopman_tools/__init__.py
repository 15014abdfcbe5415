"""koopman_tools: audit the latent dynamics of kippo checkpoints (spectrum and per-mode evidence,
multi-step prediction against affine DMDc/EDMDc baselines, latent LQR, robustness to observation and
action noise in koopman_tools.robustness) with functions a notebook, the CLI (`kippo inspect`) and the
viewer share. Imports flow viz -> koopman_tools -> kippo.
pykoopman is imported only when an observable-based EDMDc predictor is fitted."""

from koopman_tools.control import (BaselineLQRController, LatentLQRController, NotStabilisableError, controllability, lqr,
                                   run_controller)
from koopman_tools.loading import LoadedModel, NoLatentModelError, load
from koopman_tools.modes import ModeEvidence, latent_modes, linear_modes, match_modes, mode_evidence
from koopman_tools.prediction import evaluate_predictions, plot_errors
from koopman_tools.predictors import (BASELINES, DEFAULT_BASELINES, LEARNED, LEARNED_PREDICTORS, PREDICTORS, BasePredictor,
                                      Predictor, fit_predictors, learned_predictors, make_predictor)
from koopman_tools.regression import fit_affine
from koopman_tools.report import inspect
from koopman_tools.spectrum import Spectrum, plot_spectrum, spectrum
from koopman_tools.trajectories import Trajectories, collect, latent_pca
from koopman_tools.windows import make_windows, split_episodes

__all__ = [
    "BASELINES", "BaselineLQRController", "BasePredictor", "DEFAULT_BASELINES", "LEARNED", "LEARNED_PREDICTORS",
    "LatentLQRController", "LoadedModel",
    "ModeEvidence", "NoLatentModelError", "NotStabilisableError", "PREDICTORS", "Predictor", "Spectrum",
    "Trajectories", "collect", "controllability", "evaluate_predictions", "fit_affine", "fit_predictors", "inspect",
    "latent_modes", "latent_pca", "learned_predictors", "linear_modes", "load", "lqr", "make_predictor", "make_windows", "match_modes",
    "mode_evidence", "plot_errors", "plot_spectrum", "run_controller", "spectrum", "split_episodes",
]
