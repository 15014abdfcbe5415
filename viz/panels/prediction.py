"""The prediction from the frame on screen: the learned predictor koopman_tools scores (`kippo
inspect`), fed the episode's applied actions over the horizon H. The panel holds its controls
(horizon, ghost, latent view), the predicted-vs-actual chart and the latent view (the latent
track and the predicted branch, in 3D beside the scene); the scene draws the ghost at the step
ghost_k() names. Without a latent model (a PPO/RPO checkpoint) it only says so."""

from __future__ import annotations

from typing import Optional

import numpy as np

from viz import data as vdata
from viz.latent_view import LatentView
from viz.panels.base import Panel
from viz.panels.charts import PredictionChart


class PredictionPanel(Panel):
    title = "Prediction"

    def __init__(self, viewer) -> None:
        super().__init__(viewer)
        gui, scene = viewer.server.gui, viewer.scene
        self.predictor = self._predictor()
        self.chart: Optional[PredictionChart] = None
        self.latent_view: Optional[LatentView] = None
        self.horizon_slider = self.ghost_checkbox = self.ghost_step_slider = self.latent_checkbox = None
        with gui.add_folder(self.title):
            if not viewer.has_latent:
                gui.add_markdown("No latent model in this checkpoint (a PPO/RPO baseline): nothing to predict.")
                return
            H = viewer.horizon
            self.horizon_slider = gui.add_slider("Horizon H", min=1, max=max(64, H), step=1, initial_value=H)
            self.ghost_checkbox = gui.add_checkbox("Ghost (predicted state)", initial_value=scene.ghost is not None,
                                                   disabled=scene.ghost is None)
            self.ghost_step_slider = gui.add_slider("Ghost at step t+k, k", min=1, max=max(64, H), step=1,
                                                    initial_value=H, disabled=scene.ghost is None)
            self.latent_checkbox = gui.add_checkbox("Latent view", initial_value=True)
            note = ("ghost: magenta, the model's prediction of step t+k decoded to qpos/qvel "
                    "(the root coordinates the observation omits, e.g. x, from the actual frame)"
                    if scene.ghost is not None else "no ghost: " + scene.no_ghost)
            gui.add_markdown(f"<small>{note}</small>")
            self.chart = PredictionChart(gui, scene.dim_names)
            for h in (self.horizon_slider, self.ghost_checkbox, self.ghost_step_slider, self.latent_checkbox,
                      self.chart.dropdown):
                h.on_update(lambda _: viewer.redraw())
        pos, hs = viewer.latent_place
        self.latent_view = LatentView(viewer.server, "/latent", self._latent_pca(), half_size=hs, position=pos)

    def _predictor(self):
        return vdata.make_predictor(self.viewer.model) if self.viewer.has_latent else None

    def _latent_pca(self):
        return vdata.latent_pca(np.concatenate([ep.latents for ep in self.viewer.episodes]), n=3)

    def predict(self, episode: int, frame: int) -> Optional[vdata.Prediction]:
        """The frame's prediction over the horizon on the slider (None without a latent model or
        at the episode's last state): what every part draws this frame."""
        ep = self.viewer.episodes[episode]
        if self.predictor is None or frame >= ep.length:
            return None
        return vdata.predict_from(self.predictor, self.viewer.model, ep, frame, int(self.horizon_slider.value))

    def ghost_k(self, prediction) -> Optional[int]:
        """The step k of `prediction` the ghost shows, None when it is hidden."""
        if prediction is None or not self.ghost_checkbox.value:
            return None
        return min(int(self.ghost_step_slider.value), len(prediction.steps) - 1)

    def render(self, episode, frame, prediction) -> None:
        if self.chart is not None:
            self.chart.update(prediction)
        if self.latent_view is not None:
            shown = bool(self.latent_checkbox.value)
            self.latent_view.set_visible(shown)
            if shown:
                self.latent_view.update(episode, self.viewer.episodes[episode].latents, frame,
                                        None if prediction is None else prediction.latents)

    def reload(self) -> None:
        self.predictor = self._predictor()
        if self.latent_view is not None:
            self.latent_view.set_pca(self._latent_pca())
