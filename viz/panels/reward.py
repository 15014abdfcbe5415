"""Reward and return of the current episode up to the current frame."""

from __future__ import annotations

from viz.panels.base import Panel
from viz.panels.charts import RewardChart


class RewardPanel(Panel):
    title = "Reward"

    def __init__(self, viewer) -> None:
        super().__init__(viewer)
        with viewer.server.gui.add_folder(self.title):
            self.chart = RewardChart(viewer.server.gui)

    def render(self, episode, frame, prediction) -> None:
        self.chart.update(episode, self.viewer.episodes[episode].rewards, frame)

    def reload(self) -> None:
        self.chart.forget()
