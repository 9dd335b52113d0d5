"""The similarity view of one browser: the last answer's node similarities and heatmap grid
and their shared colour range (state), the Heatmap folder (``panels.HeatmapPanel``) and the
heatmap layer (``layers.HeatmapLayer``); it also colours the level's nodes and writes the
colour legend of the Query folder.
"""

from __future__ import annotations

import math
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from . import colors as C
from .backend import optional_method
from .errors import ViewerError
from .panels import HeatmapPanel
from .scene import downsample_grid, heatmap_mask

if TYPE_CHECKING:  # pragma: no cover
    from .host import SessionHost


def _field(obj: Any, name: str) -> Any:
    """Attribute or dict key ``name`` of a Heatmap-like object."""
    return obj[name] if isinstance(obj, dict) else getattr(obj, name)


class HeatmapView:
    """Node colours, heatmap and legend of one browser (implements ``actions.HeatmapActions``).

    ``legend`` and ``colorbar`` are the Query folder's legend controls (``QueryPanel``)."""

    def __init__(self, host: SessionHost, gui: Any, legend: Any, colorbar: Any) -> None:
        self.host = host
        cfg = host.config
        self.panel = HeatmapPanel(gui, self, cfg.heatmap_opacity, cfg.heatmap_mask)
        self.layer = host.layers.heatmap
        self.legend = legend
        self.colorbar = colorbar
        self.node_similarities: np.ndarray | None = None  # [K]
        self.heatmap: dict | None = None  # {"xs", "ys", "sims", "mask", "height", "resolution"}
        self.color_range: tuple[float, float] | None = None
        self._gen = 0
        self._compute_lock = threading.Lock()

    def reset(self) -> None:
        """Another level is shown: no similarities, no heatmap."""
        self.node_similarities = self.heatmap = self.color_range = None

    def show_similarities(self, sims: np.ndarray | None) -> None:
        """A new answer: its node similarities; the old heatmap is gone (the caller clears the
        layer and calls :meth:`apply_colors`)."""
        self.node_similarities, self.heatmap = sims, None

    def configure(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Ranges and initial values of the height and cell-size sliders for a level of bounds ``lo, hi``."""
        host = self.host
        e = host.frame.extent
        res0 = host.config.heatmap_resolution_m or e / 64.0
        step = float(10 ** math.floor(math.log10(max(e / 1000.0, 1e-3))))
        hp = self.panel

        def go() -> None:
            r = hp.resolution
            r.min, r.max, r.step = step, max(step * 10, round(e / 10.0, 3)), step
            r.value = float(np.clip(round(res0 / step) * step, r.min, r.max))
            h = hp.height
            h.min, h.max, h.step = float(lo[2]) - 2.0, float(hi[2]) + 2.0, 0.05
            h.value = float(np.clip(round(host.start_plane_z / 0.05) * 0.05, h.min, h.max))
        host.sync(go)

    # ------------------------------------------------------------------ heatmap
    def update(self, height: float | None = None, resolution: float | None = None) -> Any:
        """(Re)compute the last query's heatmap at ``height`` (world z) and ``resolution`` (m);
        returns its handle, or None (no query, no backend heatmap, or the view changed meanwhile)."""
        host, hp = self.host, self.panel
        with host.lock:
            def go() -> None:
                if height is not None:
                    hp.height.value = float(height)
                if resolution is not None:
                    hp.resolution.value = float(resolution)
            host.sync(go)
            fn = optional_method(host.backend, "heatmap")
            if fn is None:
                hp.info.content = "*The backend provides no heatmap.*"
                return None
            if host.last_text is None:
                return None
            key = (host.site_id, host.level, host.last_text, id(host.last_response))
            lo, hi = (np.asarray(b, dtype=np.float64) for b in host.lamp_map.bounds())
            span = np.maximum(hi[:2] - lo[:2], 1e-6)
            res = max(float(hp.resolution.value), float(math.sqrt(span[0] * span[1] / host.config.heatmap_max_cells)))
            z = float(hp.height.value)
            hp.info.content = "*Computing…*"
        hm = fn(key[0], key[1], key[2], z, res)  # many field evaluations: outside the lock
        grid = self._grid(hm, res)
        with host.lock:
            if key != (host.site_id, host.level, host.last_text, id(host.last_response)):
                return None  # another level or query is shown now
            self.heatmap = grid
            with host.client.atomic():
                self.apply_colors()
            return self.layer.image

    def _grid(self, hm: Any, res: float) -> dict:
        xs = np.asarray(_field(hm, "xs"), dtype=np.float64)  # [W]
        ys = np.asarray(_field(hm, "ys"), dtype=np.float64)  # [H]
        sims = np.asarray(_field(hm, "sims"), dtype=np.float32)  # [H, W]
        if sims.shape != (len(ys), len(xs)) or not len(xs) or not len(ys):
            raise ViewerError(f"heatmap sims have shape {sims.shape}, expected (len(ys), len(xs)) = "
                              f"{(len(ys), len(xs))} with at least one cell")
        xs, ys, sims = downsample_grid(xs, ys, sims, self.host.config.heatmap_max_cells)
        return {"xs": xs, "ys": ys, "sims": sims, "height": float(_field(hm, "height")),
                "resolution": float(xs[1] - xs[0]) if len(xs) > 1 else res}

    def cells_mask(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """``[H, W]`` bool: where the heatmap is drawn, per the "Draw over" control."""
        mode = self.panel.mask.value
        if mode == "all":
            return np.ones((len(ys), len(xs)), dtype=bool)
        plan = getattr(self.host.lamp_map, "floorplan", None) if mode == "free_or_visited" else None
        return heatmap_mask(xs, ys, plan=plan, visited_xy=self.host.visited_xy, radius=self.host.visit_radius())

    def redraw(self) -> None:
        """Opacity or mask changed: redraw from the cached grid (no new field evaluations)."""
        with self.host.lock:
            if self.heatmap is not None:
                with self.host.client.atomic():
                    self.apply_colors()

    def apply_colors(self) -> None:
        """Colour nodes and heatmap by similarity on one viridis range, taken over the nodes and
        the heatmap cells that are drawn (free / visited space)."""
        host = self.host
        hm = self.heatmap
        if hm is not None:
            hm["mask"] = self.cells_mask(hm["xs"], hm["ys"])
        hm_sims = None if hm is None else np.where(hm["mask"], hm["sims"], np.nan)
        if self.node_similarities is None and hm_sims is None:
            self.color_range = None
            host.layers.level.color_nodes(None)
            self.update_legend()
            return
        lo, hi = C.value_range(self.node_similarities, hm_sims)
        self.color_range = (lo, hi)
        if self.node_similarities is not None:
            host.layers.level.color_nodes(C.viridis(self.node_similarities, lo, hi))  # [K, 3]
        if hm is not None:
            hp, frame, cfg = self.panel, host.frame, host.config
            self.layer.draw(frame, hm["xs"], hm["ys"], hm["sims"], hm["mask"], lo, hi,
                            frame.origin[2] - frame.lift, float(hp.opacity.value), host.layers.floor.colors_at,
                            max_side=cfg.heatmap_max_image_side, max_upsample=cfg.heatmap_max_upsample,
                            visible=bool(hp.show.value))
            hp.info.content = (f"{hm['sims'].shape[1]}×{hm['sims'].shape[0]} cells of {hm['resolution']:.2f} m at "
                               f"z = {hm['height']:.2f} m; drawn on {int(hm['mask'].sum())} "
                               f"({hp.mask.value.replace('_', ' ')}).")
        self.update_legend()

    def update_legend(self) -> None:
        rng = self.color_range
        self.colorbar.visible = rng is not None
        if rng is None:
            self.legend.content = ("*No per-node similarities from the backend: nodes keep their colour.*"
                                   if self.host.last_response is not None else "")
            return
        what = [w for w, on in (("nodes", self.node_similarities is not None), ("heatmap", self.heatmap is not None))
                if on]
        self.legend.content = (f"**Cosine similarity** ({' and '.join(what)}, viridis): {rng[0]:.3f} (purple) → "
                               f"{rng[1]:.3f} (yellow)")

    # ------------------------------------------------------------------ actions.HeatmapActions
    def on_heatmap_shown(self, event: Any, visible: Any) -> None:
        self.layer.set_visible(visible)

    def on_heatmap_style(self, event: Any) -> None:
        self.host.guarded(event, self.redraw)

    def on_heatmap_param(self, event: Any) -> None:
        if self.host.syncing:
            return
        with self.host.lock:
            self._gen += 1
            gen = self._gen
        with self._compute_lock:  # coalesce slider drags: only the latest request is computed
            if gen != self._gen:
                return
            self.host.guarded(event, self.update)
