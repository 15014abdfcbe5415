"""K's spectrum (supported modes filled) and the prediction error vs horizon of the learned model
against the baselines: the numbers `kippo inspect` reports (viz.analysis, from koopman_tools),
computed off the render thread once the first frame is drawn, and again for each newer
checkpoint under --follow."""

from __future__ import annotations

import threading
import traceback

from viz import analysis
from viz.panels.base import Panel
from viz.panels.charts import add_error_chart


class LatentDynamicsPanel(Panel):
    title = "Latent dynamics"

    def __init__(self, viewer) -> None:
        super().__init__(viewer)
        gui = viewer.server.gui
        self.enabled = viewer.has_latent and viewer.analysis
        self.done = False  # the analysis of the checkpoint on screen is shown
        self._shown: list = []  # the image and chart handles on screen
        self._todo = threading.Event()  # one worker: reloads during a computation coalesce into one more
        self._stopped = threading.Event()
        self._thread: threading.Thread | None = None
        self.folder = gui.add_folder(self.title, expand_by_default=True)
        with self.folder:
            self.md = gui.add_markdown("computing…" if self.enabled else
                                       ("no latent model: no spectrum" if not viewer.has_latent else "off"))

    def start(self) -> None:
        if self.enabled:
            self._todo.set()
            self._thread = threading.Thread(target=self._run, daemon=True, name="kippo-view-analysis")
            self._thread.start()

    def reload(self) -> None:
        if self.enabled:
            self.done = False
            self.md.content = "computing the newer checkpoint's spectrum and errors…"
            self._todo.set()

    def stop(self) -> None:
        self._stopped.set()
        self._todo.set()
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout=2)  # a baseline fit may still run: it is a daemon thread

    def _run(self) -> None:
        while True:
            self._todo.wait()
            self._todo.clear()
            if self._stopped.is_set():
                return
            v = self.viewer
            with v._render_lock:  # a consistent pair (reload swaps both under this lock)
                model, traj = v.model, v.traj
            self._compute(model, traj)

    def _compute(self, model, traj) -> None:
        v = self.viewer
        try:
            res = analysis.compute(model, traj, max(v.horizon, 10), baseline=v.baseline)
        except Exception as e:  # shown, not raised: the rest of the viewer still works
            v.errors.append(traceback.format_exc())
            self.md.content = f"analysis failed: {type(e).__name__}: {e}"
            return
        if self._stopped.is_set() or self._todo.is_set():  # stopped, or already stale: the next one draws
            return
        gui = v.server.gui
        for h in self._shown:
            h.remove()
        self._shown = []
        self.md.content = res.summary + "".join(f"  \n*{n}*" for n in res.notes)
        with self.folder:
            if res.spectrum_png is not None:
                self._shown.append(gui.add_image(res.spectrum_png, label="eigenvalues of K", format="png"))
            if res.errors and len(res.horizons):
                self._shown.append(add_error_chart(gui, res.horizons, res.errors, "mean |x̂ − x| (normalised)"))
        self.done = True
