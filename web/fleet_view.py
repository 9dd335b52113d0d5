"""The fleet view of one browser: the fleet query it shows (state), the Live fleet folder
(``panels.LivePanel``) and the live layer (``layers.LiveLayer``: goal markers, the newest
routes, one tag per robot). The fleet's list itself is shared by every browser
(``live.LiveFleet``, the viewer's); this view draws the entries on the level it shows.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from . import colors as C
from .convert import camera_pose_of, path_points
from .panels import LivePanel, entry_label, set_options

if TYPE_CHECKING:  # pragma: no cover
    from .host import SessionHost
    from .live import LiveEntry


class FleetView:
    """The shared fleet feed as one browser shows it (implements ``actions.LiveActions``)."""

    def __init__(self, host: SessionHost, gui: Any) -> None:
        self.host = host
        self.fleet = host.viewer.live
        self.panel = LivePanel(gui, self, host.config.live_keep)
        self.layer = host.layers.live
        self.selected_live: int | None = None

    def reset(self) -> None:
        self.selected_live = None

    def on_live(self, entries: list[LiveEntry]) -> None:
        """The shared fleet list changed (called on the live worker)."""
        host = self.host
        with host.lock:
            newest = entries[0] if entries else None
            follow = bool(self.panel.follow.value)
            if follow and newest is not None and newest.seq != self.selected_live and newest.site_id == host.site_id \
                    and newest.level != host.level and newest.level in host.levels(host.site_id):
                host.select(host.site_id, newest.level)  # follow the robot to its level
                return self._follow(newest)
            with host.client.atomic():
                self.draw(entries)
            if follow and newest is not None and newest.seq != self.selected_live:
                self._follow(newest)

    def _follow(self, entry: LiveEntry) -> None:
        host = self.host
        if (entry.site_id, entry.level) == (host.site_id, host.level):
            self.select_live(entry.seq)
            host.move_camera(host.frame.to_scene(self._entry_points(entry)))

    def on_follow(self, on: bool) -> None:
        entries = self.fleet.snapshot()
        if on and entries:
            self.on_live(entries)

    def _entry_points(self, entry: LiveEntry) -> np.ndarray:
        coarse, fine = path_points(entry.response)
        return np.concatenate([coarse, fine, camera_pose_of(entry.response.get("goal") or {}, "/goal")[None, :3]], 0)

    def draw(self, entries: list[LiveEntry]) -> None:
        """Draw the entries on the level shown, and list them all (under the session's lock)."""
        host = self.host
        here = [e for e in entries if (e.site_id, e.level) == (host.site_id, host.level)]
        if host.lamp_map is not None:
            self.layer.draw(host.frame, here, host.config.live_routes, self.on_click)
            if self.selected_live is not None and not any(e.seq == self.selected_live for e in entries):
                self.selected_live = None
                self.layer.select(host.frame, None)
        self._update_list(entries)

    def on_click(self, seq: int) -> None:
        self.host.guarded(None, self.select_live, seq)

    def select_live(self, seq: int | None) -> None:
        """Show fleet query ``seq``: its route and goal highlighted (amber), its details listed."""
        host = self.host
        with host.lock:
            entry = None if seq is None else self.fleet.find(seq)
            if entry is not None and (entry.site_id, entry.level) != (host.site_id, host.level) \
                    and entry.site_id in [str(s["site_id"]) for s in host.sites] \
                    and entry.level in host.levels(entry.site_id):
                host.select(entry.site_id, entry.level)
            self.selected_live = entry.seq if entry is not None else None
            if host.lamp_map is not None:
                self.layer.select(host.frame, entry)
            lp = self.panel
            if entry is None:
                lp.details.content = ""
            else:
                g = entry.response.get("goal") or {}
                lp.details.content = (f"**{entry.client_id or 'unnamed client'}** asked `{entry.text}` at "
                                      f"{time.strftime('%H:%M:%S', time.localtime(entry.received))}: goal score "
                                      f"{g.get('score', float('nan')):.3f} on {entry.site_id}/{entry.level} "
                                      f"(route and goal in amber)")
                host.sync(lambda: setattr(lp.entry, "value", entry_label(entry))
                          if entry_label(entry) in lp.entry.options else None)

    def _update_list(self, entries: list[LiveEntry]) -> None:
        host, lp = self.host, self.panel
        host.sync(lambda: setattr(lp.live, "value", self.fleet.on))
        current = next((entry_label(e) for e in entries if e.seq == self.selected_live), None)
        host.sync(lambda: set_options(lp.entry, [entry_label(e) for e in entries], current))
        if not self.fleet.on:
            lp.list.content = "*Live mode is off.*"
            return
        if not entries:
            lp.list.content = "*Waiting for queries to POST /v1/query…*"
            return
        shown = entries[:10]
        rows = []
        for e in shown:
            rgb = "#%02x%02x%02x" % C.client_color(e.client_id, e.seq)
            here = "" if (e.site_id, e.level) == (host.site_id, host.level) else " (other level)"
            rows.append(f"- <span style='color:{rgb}'>●</span> {e.row()}{here}")
        more = len(entries) - len(shown)
        lp.list.content = "\n".join(rows) + (f"\n\n*…and {more} older (keeping the last "
                                             f"{self.fleet.keep}); pick any under Show query.*" if more else "")

    # ------------------------------------------------------------------ actions.LiveActions
    def on_live_mode(self, event: Any, on: bool) -> None:
        if not self.host.syncing:
            self.host.guarded(event, self.host.viewer.set_live, on)

    def on_follow_changed(self, event: Any, on: bool) -> None:
        self.host.guarded(event, self.on_follow, on)

    def on_live_chosen(self, event: Any, seq: int | None) -> None:
        if not self.host.syncing:
            self.host.guarded(event, self.select_live, seq)
