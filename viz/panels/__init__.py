"""The viewer's side panels, below the timeline, in PANELS' order. Adding a panel is one module
here (a viz.panels.base.Panel) and one entry in PANELS; the viewer builds, renders, reloads and
stops each through that protocol (viz.parts.Part).

    PredictionPanel      the prediction from the frame: horizon, ghost and latent view controls,
                         predicted vs actual, the latent view (the frame's prediction comes from it)
    RewardPanel          reward and return of the episode up to the frame
    LatentDynamicsPanel  K's spectrum and error vs horizon against the baselines (koopman_tools)
    TrainingPanel        K's eigenvalue paths, CTE and EWMA over the training (latent_history.npz)

charts holds the uPlot helpers the panels share."""

from viz.panels.base import Panel
from viz.panels.charts import PredictionChart, RewardChart, add_error_chart
from viz.panels.latent_dynamics import LatentDynamicsPanel
from viz.panels.prediction import PredictionPanel
from viz.panels.reward import RewardPanel
from viz.panels.training import TrainingPanel

PANELS: tuple[type[Panel], ...] = (PredictionPanel, RewardPanel, LatentDynamicsPanel, TrainingPanel)

__all__ = ["PANELS", "LatentDynamicsPanel", "Panel", "PredictionChart", "PredictionPanel", "RewardChart", "RewardPanel",
           "TrainingPanel", "add_error_chart"]
