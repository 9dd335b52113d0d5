"""The operators' 3D viewer (viser). The service hands it a ``ViewerBackend``.

    from web import start_viewer
    viewer = start_viewer(backend, host="127.0.0.1", port=8080)
    print(viewer.url)   # each browser that opens it gets its own view (viewer.sessions)
"""

from .backend import OPTIONAL_METHODS, QueryCallback, ViewerBackend, ViewerBackendExtras, check_backend
from .config import ViewerConfig
from .live import LiveEntry, LiveFleet
from .session import ClientSession
from .viewer import LampViewer, ViewerError, start_viewer

__all__ = [
    "ClientSession",
    "LampViewer",
    "LiveEntry",
    "LiveFleet",
    "OPTIONAL_METHODS",
    "QueryCallback",
    "ViewerBackend",
    "ViewerBackendExtras",
    "ViewerConfig",
    "ViewerError",
    "check_backend",
    "start_viewer",
]
