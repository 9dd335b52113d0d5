"""The operators' 3D viewer (viser): a view per browser, a live fleet layer shared by all.

    LampViewer          the server: sessions by client id, the shared live fleet, start-up progress
      ClientSession     one browser (session.py): its site/level, camera, status and map panel,
                        composing three views (each state + panel + layer):
        QueryView       query_view.py: start, request, answer (QueryPanel, QueryLayer)
        HeatmapView     heatmap_view.py: node colours, heatmap, legend (HeatmapPanel, HeatmapLayer)
        FleetView       fleet_view.py: the live fleet as this browser shows it (LivePanel, LiveLayer)
        panels.py       StatusPanel, MapPanel, QueryPanel, HeatmapPanel, LivePanel (client.gui),
                        calling the actions of actions.py (implemented by the session and views)
        layers.py       FloorLayer, LevelLayer, HeatmapLayer, QueryLayer, LiveLayer (client.scene)
      LiveFleet         live.py: the last N queries sent to POST /v1/query, shared

Each browser gets its own GUI and scene through viser's per-client API, so one operator's
search never changes what another sees; the fleet's queries are one shared list, drawn in
every browser on the level it shows.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import viser

from .backend import check_backend
from .config import ViewerConfig
from .errors import ViewerError
from .live import LiveFleet
from .panels import progress_of
from .session import ClientSession

log = logging.getLogger(__name__)

__all__ = ["LampViewer", "ViewerError", "start_viewer"]


class LampViewer:
    """A running viewer. Create it with :func:`start_viewer`."""

    def __init__(self, backend: Any, server: viser.ViserServer, config: ViewerConfig, host: str):
        check_backend(backend)
        self.backend = backend
        self.server = server
        self.config = config
        self.host = host
        self.sessions: dict[int, ClientSession] = {}
        """One per connected browser, by viser client id."""
        self.live = LiveFleet(backend, config.live_keep)
        """The shared fleet feed (every session listens)."""
        self._lock = threading.Lock()
        self._removers: dict[int, Any] = {}
        self._progress: dict | None = None
        self._stopped = threading.Event()
        self._poller: threading.Thread | None = None

        server.gui.configure_theme(show_share_button=False, control_width="medium")
        # No share tunnels to an outside host, even if a client asks without the button.
        server.request_share_url = lambda *a, **k: None  # type: ignore[method-assign]
        server.scene.set_up_direction("+z")
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        if config.live_on_start:
            self.live.start()
        if callable(getattr(backend, "progress", None)):
            self._poller = threading.Thread(target=self._poll_progress, name="lamp-viewer-progress", daemon=True)
            self._poller.start()

    # ------------------------------------------------------------------ public
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("", "0.0.0.0", "::") else self.host
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/"

    def stop(self) -> None:
        """Leave the live feed and stop the server (frees the port)."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        self.live.stop()
        self.server.stop()

    def session(self, client_id: int | None = None, timeout: float = 0.0) -> ClientSession:
        """The session of ``client_id`` (default: the only or first one), waiting up to ``timeout`` s."""
        end = time.monotonic() + timeout
        while True:
            with self._lock:
                if client_id is None and self.sessions:
                    return next(iter(self.sessions.values()))
                if client_id in self.sessions:
                    return self.sessions[client_id]  # type: ignore[index]
            if time.monotonic() >= end:
                raise KeyError(f"no viewer session for client {client_id}; sessions: {sorted(self.sessions)}")
            time.sleep(0.02)

    def refresh_sites(self) -> None:
        """Maps were imported, replaced or deleted: every browser re-reads the site list."""
        for s in self._all_sessions():
            s.guarded(None, s.refresh_sites)

    def set_live(self, enabled: bool) -> None:
        """Subscribe to (or leave) the backend's query stream; shared by every browser."""
        if enabled:
            self.live.start()
        else:
            self.live.stop()
            self.live.entries.clear()
        for s in self._all_sessions():
            with s.lock:
                s.fleet.draw(self.live.snapshot())

    def wait_live(self, timeout: float = 5.0) -> bool:
        return self.live.wait(timeout)

    def set_progress(self, info: dict | None) -> None:
        """Start-up progress ``{"state", "stage", "progress" (0-1), "detail"}`` (None: ready);
        every browser shows it while the site loads."""
        self._progress = info
        for s in self._all_sessions():
            s.show_progress()

    def progress_info(self) -> tuple[str | None, float | None, str]:
        return progress_of(self._progress)

    # ------------------------------------------------------------------ sessions
    def _all_sessions(self) -> list[ClientSession]:
        with self._lock:
            return list(self.sessions.values())

    def _on_connect(self, client: Any) -> None:
        if self._stopped.is_set():
            return
        if self.config.access is not None and not self._admitted(client):
            return
        try:
            s = ClientSession(self, client)
            with self._lock:
                self.sessions[client.client_id] = s
                self._removers[client.client_id] = self.live.listen(s.fleet.on_live)
            s.show_progress()
            s.guarded(None, s.refresh_sites)
            with s.lock:
                s.fleet.draw(self.live.snapshot())
            s.ready.set()
        except Exception:  # noqa: BLE001 - one browser failing must not stop the viewer
            log.exception("could not set up the viewer for client %s", getattr(client, "client_id", "?"))

    def _admitted(self, client: Any) -> bool:
        """``config.access`` on the client's websocket handshake; refused: a notice, no session (so
        nothing of the maps is sent to it). A handshake that cannot be read refuses (fails closed)."""
        path, headers = "", {}
        try:  # viser keeps each client's websockets connection; its handshake request has the cookies
            conn = self.server._websock_server._live_connections[client.client_id]
            path, headers = conn.request.path, dict(conn.request.headers.raw_items())
            ok = bool(self.config.access(path, headers))
        except Exception:  # noqa: BLE001 - unreadable handshake (another viser): refuse
            log.exception("viewer access: cannot read the handshake of client %s", client.client_id)
            ok = False
        if not ok:
            log.info("viewer access refused to client %s (no valid viewer link)", client.client_id)
            try:
                client.gui.add_markdown("**This viewer needs a link.** Ask the API for one with a read key: "
                                        "`GET /v1/viewer-link` (`Authorization: Bearer <read key>`), then open "
                                        "the `url` it answers.")
            except Exception:  # noqa: BLE001 - the browser may be gone already
                pass
        return ok

    def _on_disconnect(self, client: Any) -> None:
        with self._lock:
            self.sessions.pop(client.client_id, None)
            remove = self._removers.pop(client.client_id, None)
        if remove is not None:
            remove()

    def _poll_progress(self) -> None:
        """Ask the backend for start-up progress once a second until it is ready."""
        while not self._stopped.wait(1.0):
            try:
                info = self.backend.progress()
            except Exception:  # noqa: BLE001 - progress is informational
                log.debug("backend progress failed", exc_info=True)
                continue
            changed = info != self._progress
            if changed:
                self.set_progress(info)
            if not isinstance(info, dict) or info.get("state") == "ready":
                self.refresh_sites()
                return


def start_viewer(backend: Any, host: str = "127.0.0.1", port: int = 8080, *,
                 config: ViewerConfig | None = None, verbose: bool = False) -> LampViewer:
    """Start the viewer on ``host:port`` (port 0: any free port; a busy port moves to the
    next free one — read ``LampViewer.url``). Each browser that connects gets its own view."""
    check_backend(backend)
    server = viser.ViserServer(host=host, port=int(port), label="LAMP viewer", verbose=verbose)
    try:
        return LampViewer(backend, server, config or ViewerConfig(), host)
    except BaseException:
        server.stop()
        raise
