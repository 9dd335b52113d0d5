"""The viewer's error (its own module, so every part of ``web/`` can raise it)."""

from __future__ import annotations

from lamp_core.errors import LampError


class ViewerError(LampError, ValueError):
    """Bad use of the viewer (unknown site or level, empty goal text, ...)."""

    code = "VIEWER_ERROR"
