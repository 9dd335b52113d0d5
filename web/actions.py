"""What the GUI panels may call: one small interface per panel.

Panels (``panels.py``) build controls and forward each control's event to these methods;
they never see the session or the viewer. ``ClientSession`` implements :class:`MapActions`,
the views implement the others (``query_view.QueryView``, ``heatmap_view.HeatmapView``,
``fleet_view.FleetView``). Each method gets the control's event (``ev.target`` is the
control) and the value the panel read from it; the implementation decides whether the
change is the session's own (``syncing``) and reports errors in the status line.
"""

from __future__ import annotations

from typing import Any, Protocol


class MapActions(Protocol):
    """The Map folder: site, level, reload, camera buttons, what the level layer shows."""

    def on_site_chosen(self, event: Any, site: str) -> None: ...

    def on_level_chosen(self, event: Any, level: str) -> None: ...

    def on_reload(self, event: Any) -> None: ...

    def on_fit(self, event: Any) -> None: ...

    def on_top_down(self, event: Any) -> None: ...

    def on_floor_shown(self, event: Any, visible: Any) -> None: ...

    def on_edges_shown(self, event: Any, visible: Any) -> None: ...

    def on_traversal_shown(self, event: Any, visible: Any) -> None: ...

    def on_all_levels_shown(self, event: Any, on: Any) -> None: ...


class QueryActions(Protocol):
    """The Query folder: search, the start heading, a candidate picked from the list."""

    def on_search(self, event: Any) -> None: ...

    def on_start_heading(self, event: Any, degrees: float) -> None: ...

    def on_candidate_chosen(self, event: Any, index: int | None) -> None: ...


class HeatmapActions(Protocol):
    """The Heatmap folder: visibility, how it is drawn (opacity, mask), where it is computed."""

    def on_heatmap_shown(self, event: Any, visible: Any) -> None: ...

    def on_heatmap_style(self, event: Any) -> None: ...

    def on_heatmap_param(self, event: Any) -> None: ...


class LiveActions(Protocol):
    """The Live fleet folder: live mode, follow, a fleet query picked from the list."""

    def on_live_mode(self, event: Any, on: bool) -> None: ...

    def on_follow_changed(self, event: Any, on: bool) -> None: ...

    def on_live_chosen(self, event: Any, seq: int | None) -> None: ...
