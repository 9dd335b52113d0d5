"""GUI panels of one browser (viser's per-client GUI), in the manner of nerfstudio's
``viewer/control_panel.py``: each panel builds its controls on ``client.gui``, keeps them
as attributes and wires each callback right below its control. Panels only read controls
and call their actions (``actions.py``: an interface per panel, implemented by the session
and its views); state and drawing belong to the views.
"""

from __future__ import annotations

from typing import Any

import viser

from . import colors as C
from .actions import HeatmapActions, LiveActions, MapActions, QueryActions
from .config import HEATMAP_MASKS

NONE = "(none)"


class StatusPanel:
    """Title, one status line, and the service's start-up progress while it builds the demo."""

    def __init__(self, gui, title: str) -> None:
        gui.add_markdown(f"### {title}")
        self.status = gui.add_markdown("Starting…")
        self.progress = gui.add_progress_bar(0.0, visible=False)
        """Demo build progress (hidden once the service is ready)."""
        self.progress_text = gui.add_markdown("", visible=False)

    def set(self, text: str) -> None:
        self.status.content = text

    def show_progress(self, stage: str | None, fraction: float | None, detail: str = "") -> None:
        """Show (``fraction`` in [0, 1]) or hide (``fraction`` None) the build progress."""
        on = fraction is not None
        self.progress.visible = on
        self.progress_text.visible = on
        if on:
            self.progress.value = float(min(max(fraction, 0.0), 1.0)) * 100.0
            self.progress_text.content = f"**Building the demo site**: {stage or '…'} — {100 * fraction:.0f}%" + \
                                         (f"  \n{detail}" if detail else "")


class MapPanel:
    """Site and level, what the level layer shows, and the camera buttons."""

    def __init__(self, gui, actions: MapActions) -> None:
        with gui.add_folder("Map"):
            self.site = gui.add_dropdown("Site", (NONE,))

            @self.site.on_update
            def _(ev) -> None:
                actions.on_site_chosen(ev, ev.target.value)

            self.level = gui.add_dropdown("Level", (NONE,))

            @self.level.on_update
            def _(ev) -> None:
                actions.on_level_chosen(ev, ev.target.value)

            self.reload = gui.add_button("Reload sites", icon=viser.Icon.REFRESH)
            self.reload.on_click(actions.on_reload)

            self.fit = gui.add_button("Fit to result", icon=viser.Icon.ZOOM_IN,
                                      hint="Show start, route and goal of the last search")
            self.fit.on_click(actions.on_fit)

            self.top_down = gui.add_button("Top-down", icon=viser.Icon.ARROW_DOWN,
                                           hint="Look straight down on the whole level")
            self.top_down.on_click(actions.on_top_down)

            self.floor_show = gui.add_checkbox("Show floor plan", True)
            self.floor_show.on_update(lambda ev: actions.on_floor_shown(ev, ev.target.value))

            self.edges_show = gui.add_checkbox("Show edges", True)
            self.edges_show.on_update(lambda ev: actions.on_edges_shown(ev, ev.target.value))

            self.traversal_show = gui.add_checkbox("Show full traversal", False)
            self.traversal_show.on_update(lambda ev: actions.on_traversal_shown(ev, ev.target.value))

            self.all_levels = gui.add_checkbox("All levels", False,
                                               hint="Show every level of the site, stacked by elevation")
            self.all_levels.on_update(lambda ev: actions.on_all_levels_shown(ev, ev.target.value))

            self.info = gui.add_markdown("")


class QueryPanel:
    """Goal text, search, start heading, the answer and its colour legend, candidate details."""

    def __init__(self, gui, actions: QueryActions, top_k: int, start_yaw_deg: float) -> None:
        with gui.add_folder("Query"):
            self.text = gui.add_text("Goal", "", hint="What to look for, e.g. 'a red fire extinguisher'")
            self.search = gui.add_button("Search", icon=viser.Icon.SEARCH)
            self.search.on_click(actions.on_search)

            self.top_k = gui.add_slider("Top-k candidates", 1, 20, 1, top_k)

            self.start_yaw = gui.add_slider("Start heading (deg)", -180.0, 180.0, 5.0, float(start_yaw_deg))

            @self.start_yaw.on_update
            def _(ev) -> None:
                actions.on_start_heading(ev, float(ev.target.value))

            self.start_info = gui.add_markdown("")
            self.result = gui.add_markdown("*No query yet.*")
            self.legend = gui.add_markdown("")
            self.colorbar = gui.add_image(C.colorbar(256, 14), label="similarity", format="png", visible=False)

            self.candidate = gui.add_dropdown("Candidate", (NONE,), hint="Details of a candidate "
                                                                         "(or click its marker)")

            @self.candidate.on_update
            def _(ev) -> None:
                actions.on_candidate_chosen(ev, _rank(ev.target.value))

            self.candidate_info = gui.add_markdown("")


def _rank(label: str) -> int | None:
    """``"#3 …"`` -> index 2."""
    if not label.startswith("#"):
        return None
    try:
        return int(label[1:].split()[0]) - 1
    except ValueError:
        return None


class HeatmapPanel:
    """Heatmap visibility, opacity, where it is drawn, height and cell size."""

    def __init__(self, gui, actions: HeatmapActions, opacity: float, mask: str) -> None:
        with gui.add_folder("Heatmap"):
            self.show = gui.add_checkbox("Show heatmap", True)
            self.show.on_update(lambda ev: actions.on_heatmap_shown(ev, ev.target.value))

            self.opacity = gui.add_slider("Opacity", 0.1, 1.0, 0.05, float(opacity))
            self.opacity.on_update(actions.on_heatmap_style)

            self.mask = gui.add_dropdown("Draw over", HEATMAP_MASKS, initial_value=mask,
                                         hint="free_or_visited: free cells of the floor plan or near where the "
                                              "robot drove; all: the bounding box (mostly extrapolation)")
            self.mask.on_update(actions.on_heatmap_style)

            self.height = gui.add_slider("Height z (m)", -10.0, 10.0, 0.05, 0.0)
            self.height.on_update(actions.on_heatmap_param)

            self.resolution = gui.add_slider("Cell size (m)", 0.1, 10.0, 0.1, 1.0)
            self.resolution.on_update(actions.on_heatmap_param)

            self.info = gui.add_markdown("")


class LivePanel:
    """The shared fleet feed: on/off, follow, the last N queries, and one to show."""

    def __init__(self, gui, actions: LiveActions, keep: int) -> None:
        with gui.add_folder("Live fleet"):
            self.live = gui.add_checkbox("Live mode", False, hint="Show the queries robots send to POST /v1/query "
                                                                  "(shared by every browser)")
            self.live.on_update(lambda ev: actions.on_live_mode(ev, bool(ev.target.value)))

            self.follow = gui.add_checkbox("Follow live", False, hint="Show each new fleet query as it arrives")
            self.follow.on_update(lambda ev: actions.on_follow_changed(ev, bool(ev.target.value)))

            self.entry = gui.add_dropdown("Show query", (NONE,), hint=f"The last {keep} fleet queries, newest first")

            @self.entry.on_update
            def _(ev) -> None:
                actions.on_live_chosen(ev, _seq(ev.target.value))

            self.details = gui.add_markdown("")
            self.list = gui.add_markdown("")


def _seq(label: str) -> int | None:
    """``"17 · 12:00:01 …"`` -> 17."""
    head = label.split(" ", 1)[0]
    return int(head) if head.isdigit() else None


def entry_label(e: Any) -> str:
    return f"{e.seq} · {e.row()}"


def set_options(dropdown: Any, options: list[str], value: str | None) -> None:
    dropdown.options = tuple(options) or (NONE,)
    if value in options:
        dropdown.value = value


def progress_of(info: Any) -> tuple[str | None, float | None, str]:
    """``(stage, fraction, detail)`` of a backend ``progress()`` dict: ``(None, None, "")`` when
    ready (or unknown); ``fraction`` None while starting without a build in progress."""
    if not isinstance(info, dict) or info.get("state") in (None, "ready"):
        return None, None, ""
    frac = info.get("progress")
    if info.get("state") == "building_demo" and not isinstance(frac, (int, float)):
        frac = 0.0
    frac = float(frac) if isinstance(frac, (int, float)) else None
    return str(info.get("stage") or info.get("state")), frac, str(info.get("detail") or "")
