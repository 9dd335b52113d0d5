"""Domain errors of the method. The service maps each ``code`` to an HTTP status."""

from __future__ import annotations


class LampError(Exception):
    """Base class. ``code`` is a stable machine-readable identifier."""

    code = "LAMP_ERROR"

    def __init__(self, message: str, *, code: str | None = None, pointer: str | None = None):
        super().__init__(message)
        if code is not None:
            self.code = code
        self.pointer = pointer
        """JSON pointer (or field path) of the offending input, when known."""


class ConfigError(LampError, ValueError):
    code = "BAD_CONFIG"


class CaptureError(LampError, ValueError):
    """Bad capture input. The message names file, row and column where known."""

    code = "BAD_CAPTURE"

    def __init__(self, message: str, *, file: str | None = None, row: int | None = None,
                 column: str | None = None):
        where = []
        if file is not None:
            where.append(str(file))
        if row is not None:
            where.append(f"row {row}")
        if column is not None:
            where.append(f"column '{column}'")
        full = f"{': '.join([', '.join(where)])}: {message}" if where else message
        super().__init__(full)
        self.file, self.row, self.column = file, row, column


class BundleError(LampError, ValueError):
    code = "BAD_BUNDLE"


class EncoderError(LampError, RuntimeError):
    code = "ENCODER_UNAVAILABLE"


class QueryError(LampError, ValueError):
    """A query that cannot be answered. Codes: BAD_POSE, BAD_GOAL, WRONG_DIMENSION,
    NO_VALID_ROUTE, UNKNOWN_LEVEL, ..."""

    code = "BAD_QUERY"
