"""The latent trajectory in 3D: koopman_tools' PCA of all latents, the current episode as a line
(dark to light over time), a marker at the current step, and the model's predicted latent branch
from that step (magenta)."""

from __future__ import annotations

from typing import Optional

import numpy as np
import viser

TRACK_DARK = np.array([40, 70, 160], dtype=np.float64)
TRACK_LIGHT = np.array([150, 210, 255], dtype=np.float64)
BRANCH = (192, 38, 211)  # panels.PREDICTED


def _segments(p: np.ndarray) -> np.ndarray:
    """[N, 3] points -> [N - 1, 2, 3] consecutive segments (one degenerate one for N < 2)."""
    if len(p) < 2:
        p = np.concatenate([p, p]) if len(p) else np.zeros((2, 3))
    return np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)


class LatentView:
    def __init__(self, server: viser.ViserServer, root: str, pca, half_size: float = 0.6,
                 position: tuple = (0.0, 0.0, 0.0)):
        self.half_size = half_size
        self._fit(pca)
        self.root = server.scene.add_frame(root, show_axes=False, position=position)
        hs = half_size
        corners = np.array([[x, y, z] for x in (-hs, hs) for y in (-hs, hs) for z in (-hs, hs)])
        edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
        server.scene.add_line_segments(f"{root}/box", np.array([[corners[i], corners[j]] for i, j in edges], np.float32),
                                       colors=(190, 190, 190), thickness=0.004)
        self.label = server.scene.add_label(f"{root}/label", self._label_text(), position=(0.0, -hs, hs * 1.08),
                                            anchor="bottom-center")
        self.track = server.scene.add_line_segments(f"{root}/track", np.zeros((1, 2, 3), np.float32),
                                                    colors=(90, 140, 230), thickness=0.012)
        self.branch = server.scene.add_line_segments(f"{root}/branch", np.zeros((1, 2, 3), np.float32),
                                                     colors=BRANCH, thickness=0.02)
        self.marker = server.scene.add_icosphere(f"{root}/marker", radius=0.035, color=(220, 30, 30))
        self.branch_end = server.scene.add_icosphere(f"{root}/branch_end", radius=0.025, color=BRANCH)
        self._episode: Optional[int] = None
        self._track_pts: Optional[np.ndarray] = None

    def _fit(self, pca) -> None:
        self.pca = pca
        coords = np.asarray(pca.coords, dtype=np.float64)
        if coords.shape[1] < 3:  # fewer than 3 latent dimensions: pad
            coords = np.pad(coords, ((0, 0), (0, 3 - coords.shape[1])))
        self.center = coords.mean(0)
        span = float(np.abs(coords - self.center).max()) or 1.0
        self.scale = self.half_size / span

    def _label_text(self) -> str:
        ratio = getattr(self.pca, "explained_variance_ratio", None)
        txt = "latent PCA"
        if ratio is not None and len(ratio):
            txt += " (" + ", ".join(f"{100 * r:.0f}%" for r in ratio[:3]) + " var)"
        return txt

    def set_pca(self, pca) -> None:
        """Another checkpoint's latents (another encoder): a new projection, the track redrawn."""
        self._fit(pca)
        self.label.text = self._label_text()
        self._episode = None

    def to_scene(self, y: np.ndarray) -> np.ndarray:
        c = np.asarray(self.pca.project(y), dtype=np.float64)
        if c.shape[1] < 3:
            c = np.pad(c, ((0, 0), (0, 3 - c.shape[1])))
        return (c - self.center) * self.scale

    def update(self, episode: int, latents: np.ndarray, t: int, predicted: Optional[np.ndarray]) -> None:
        """latents [T + 1, L] of the episode; predicted [H + 1, L] (y_t, y_hat_1..H) or None."""
        if self._episode != episode:
            self._episode = episode
            pts = self.to_scene(latents)
            self._track_pts = pts
            seg = _segments(pts)
            w = np.linspace(0, 1, len(seg))[:, None]
            col = (TRACK_DARK * (1 - w) + TRACK_LIGHT * w).astype(np.uint8)
            self.track.points = seg
            self.track.colors = np.repeat(col[:, None, :], 2, axis=1)
        assert self._track_pts is not None
        self.marker.position = self._track_pts[min(t, len(self._track_pts) - 1)]
        if predicted is None or len(predicted) < 2:
            self.branch.visible = False
            self.branch_end.visible = False
        else:
            bp = self.to_scene(predicted)
            self.branch.points = _segments(bp)
            self.branch.colors = np.broadcast_to(np.array(BRANCH, np.uint8), (len(bp) - 1, 2, 3)).copy()
            self.branch.visible = True
            self.branch_end.position = bp[-1]
            self.branch_end.visible = True

    def set_visible(self, v: bool) -> None:
        self.root.visible = v
