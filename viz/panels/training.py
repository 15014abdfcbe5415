"""How the latent model emerged over the training: K's eigenvalue paths in the complex plane
(coloured by iteration, the unit circle, a slider to scrub through the iterations) and the CTE and
EWMA curves with the checkpoint on screen marked, from the run's latent_history.npz (written by
the trainer; format in kippo.checkpoint's docstring). Works on a finished run and, with --follow,
on one still training: each newer checkpoint re-reads the history, and a slider left at the last
iteration moves on with it.

Figures are plotly (viser sends plotly.js once, from the plotly package: no network), built on a
thread of the panel's own so that scrubbing never stalls the render loop; a burst of slider
moves draws once, at the last position. They are first drawn FIRST_FRAME_GRACE seconds after a
browser has rendered the scene once (asked through viser's get_render, a 16 x 16 picture):
plotly.js is 3.5 MB of script, and a page that evaluates it while it builds its 3D scene shows its
first frame ~2 s later on 2 cores (docs/benchmarks.md, the kippo view section). Without a browser
nothing is drawn (nor is plotly imported)."""

from __future__ import annotations

import threading
import traceback
from typing import Optional

import numpy as np

from kippo.run import latent_history
from kippo.checkpoint import run_dir_of
from viz import training_plots as tp
from viz.panels.base import Panel


FIRST_FRAME_GRACE = 2.0  # seconds between a page's first render and plotly.js


class TrainingPanel(Panel):
    title = "Training"

    def __init__(self, viewer) -> None:
        super().__init__(viewer)
        gui = viewer.server.gui
        self.history = None  # kippo.run.latent_history.LatentHistory up to the checkpoint on screen
        self.checkpoint_iteration: Optional[int] = None
        self.selected = 0  # index of the scrubbed record
        self.eig_plot = self.curve_plot = None  # viser plotly handles, made on the first draw
        self.drawn = None  # viz.training_plots.Drawn of the figure on screen
        self.draws = 0
        self.problem: Optional[str] = None  # why there is nothing to draw, when the file is unreadable
        self._lock = threading.Lock()
        self._dirty = threading.Event()
        self._stopped = threading.Event()
        self._syncing = False
        self._thread: Optional[threading.Thread] = None
        self._camera = threading.Event()  # a page has reported its camera: its canvas is up
        self.browser_ready = threading.Event()  # a page has rendered the scene (or could not be asked)
        self._client = None
        self.folder = gui.add_folder(self.title, expand_by_default=True)
        with self.folder:
            self.md = gui.add_markdown("drawn once the page has drawn its 3D scene…")
            self.slider = gui.add_slider("Iteration", min=0, max=1, step=1, initial_value=0, disabled=True,
                                         hint="scrub through the recorded iterations: their eigenvalues are ringed")

        @self.slider.on_update
        def _(event) -> None:
            if self._syncing and event.client_id is None:  # our own write from _draw
                return
            with self._lock:
                if self.history is None or not len(self.history):
                    return
                self.selected = int(np.argmin(np.abs(self.history.iteration - int(self.slider.value))))
            self._dirty.set()

    # ---- the viewer's side ---------------------------------------------------------------------
    def start(self) -> None:
        self._load()

        @self.viewer.server.on_client_connect
        def _(client) -> None:
            def seen(_) -> None:
                self._client = self._client or client
                self._camera.set()
            client.camera.on_update(seen)

        self._thread = threading.Thread(target=self._run, daemon=True, name="kippo-view-training")
        self._thread.start()

    def reload(self) -> None:
        self._load()

    def stop(self) -> None:
        self._stopped.set()
        self._dirty.set()
        if self._thread is not None:
            self._thread.join(timeout=2)

    # ---- reading and drawing ---------------------------------------------------------------------
    def _load(self) -> None:
        """The history up to the checkpoint on screen; the slider stays where the user left it, or
        at the end if it was there."""
        model = self.viewer.model
        ck_it = int(model.ckpt["iteration"])
        run_dir = run_dir_of(model.path)
        h, problem = None, None
        try:
            h = latent_history.read(run_dir) if run_dir is not None else None
        except (ValueError, OSError) as e:
            problem = f"{latent_history.HISTORY_NAME} is unreadable: {e}"
        if h is not None:
            h = h.upto(ck_it)
        with self._lock:
            old, sel = self.history, self.selected
            at_end = old is None or not len(old) or sel >= len(old) - 1
            self.history, self.checkpoint_iteration, self.problem = h, ck_it, problem
            if h is not None and len(h):
                if at_end:
                    self.selected = len(h) - 1
                else:
                    self.selected = int(np.argmin(np.abs(h.iteration - int(old.iteration[sel]))))
        self._dirty.set()

    def _wait_for_a_rendered_page(self) -> None:
        while not self._camera.wait(timeout=0.5):
            if self._stopped.is_set():
                return
        try:  # returns when the page has rendered its scene once (shaders compiled, meshes up)
            self._client.camera.get_render(16, 16, timeout=30.0)
        except Exception:  # noqa: BLE001 - a page that left or does not answer: draw anyway
            pass
        self._stopped.wait(FIRST_FRAME_GRACE)  # and has shown it: the page's main thread is free again
        self.browser_ready.set()

    def _run(self) -> None:
        self._wait_for_a_rendered_page()
        while not self._stopped.is_set():
            if not self._dirty.wait(timeout=0.5):
                continue
            self._dirty.clear()
            if self._stopped.is_set():
                return
            try:
                self._draw()
            except Exception:  # shown in the viewer's errors, the panel keeps its last figures
                self.viewer.errors.append(traceback.format_exc())

    def _draw(self) -> None:
        with self._lock:
            h, sel, ck = self.history, self.selected, self.checkpoint_iteration
            problem = self.problem
        if h is None or not len(h):
            self.md.content = problem or (
                "No latent_history.npz beside this checkpoint (a run from before kippo kept one, or a checkpoint "
                "file outside its run directory): nothing to show over training." if h is None else
                "The latent history has no record up to this checkpoint yet.")
            return
        N, L = h.eigenvalues.shape
        eig, drawn = tp.eigenvalue_figure(h, sel) if L else (None, None)
        curves = tp.curves_figure(h, sel, ck)
        gui = self.viewer.server.gui
        with self.folder:
            if eig is not None:
                if self.eig_plot is None:
                    self.eig_plot = gui.add_plotly(eig, aspect=1.1, config={"displayModeBar": False})
                else:
                    self.eig_plot.figure = eig
            if self.curve_plot is None:
                self.curve_plot = gui.add_plotly(curves, aspect=1.5, config={"displayModeBar": False})
            else:
                self.curve_plot.figure = curves
        self._syncing = True
        try:
            lo, hi = int(h.iteration[0]), int(h.iteration[-1])
            self.slider.min, self.slider.max = lo, max(hi, lo + 1)
            self.slider.disabled = N < 2
            self.slider.value = int(h.iteration[sel])
        finally:
            self._syncing = False
        self.drawn = drawn
        self.md.content = self._text(h, sel, ck, drawn)
        self.draws += 1

    @staticmethod
    def _text(h, sel: int, ck: Optional[int], drawn) -> str:
        N, L = h.eigenvalues.shape
        i = int(h.iteration[sel])
        fmt = lambda x, spec: "–" if not np.isfinite(x) else format(float(x), spec)
        lines = [f"**{N} iterations recorded** ({int(h.iteration[0])}–{int(h.iteration[-1])}), "
                 + (f"{L} eigenvalues each: {drawn.points} points drawn"
                    + (f" (every {drawn.stride}th iteration)" if drawn.stride > 1 else "") if L else
                    "no latent model (EWMA only)")]
        if L:
            lines.append(f"iteration **{i}** (step {int(h.global_step[sel])}): spectral radius "
                         f"**{fmt(h.spectral_radius[sel], '.4f')}**, {int(h.unstable[sel])} outside the unit circle, "
                         f"CTE {fmt(h.cte[sel], '.4g')}, EWMA {fmt(h.ewma[sel], '.1f')}")
        else:
            lines.append(f"iteration **{i}** (step {int(h.global_step[sel])}): EWMA {fmt(h.ewma[sel], '.1f')}")
        lines.append(f"<small>ringed: iteration {i}; ◆ on the curves: the checkpoint on screen (iteration {ck})</small>")
        return "  \n".join(lines)
