"""Service settings: one pydantic-settings class read from ``LAMP_*`` environment variables.

Every value is validated at start-up; :func:`load_settings` turns a validation failure
into one :class:`SettingsError` whose message names each bad variable and its value.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from lamp_core.errors import ConfigError
from lamp_core.query import DEFAULT_MAX_START_DISTANCE_M, DEFAULT_MAX_TEXT_LENGTH

ENV_PREFIX = "LAMP_"
DEMO_PRESETS = ("tiny", "small", "campus", "building")
"""Simulator presets the embedded demo can build (``none`` disables the demo)."""
_DEVICE_RE = re.compile(r"^(cpu|mps|cuda(:\d+)?)$")


class SettingsError(ConfigError):
    """Bad service settings; the message names every offending ``LAMP_*`` variable."""

    code = "BAD_SETTINGS"


class Settings(BaseSettings):
    """Configuration of the LAMP service (environment variables ``LAMP_<NAME>``)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore", validate_default=True,
                                      frozen=True)

    data_dir: Path = Path("./data")
    """Where the database (SQLite default), imported map bundles and the demo cache live."""
    database_url: str | None = None
    """SQLAlchemy URL; default ``sqlite:///<data_dir>/lamp.db``. PostgreSQL:
    ``postgresql+psycopg://user:pass@host/db``."""
    sync_interval_s: float = Field(2.0, ge=0.05, le=3600)
    """Longest time between two checks of the database for maps replaced or deleted by another
    replica (seconds). On PostgreSQL a ``LISTEN/NOTIFY`` connection usually brings a swap sooner;
    this is the bound when notifications are lost. A replica serves the new version within
    about this interval plus the time to load the bundle."""
    listen: bool = True
    """On PostgreSQL, hold a ``LISTEN`` connection so swaps by other replicas arrive at once
    (polling every ``LAMP_SYNC_INTERVAL_S`` continues as the fallback)."""
    admin_keys: str = ""
    """Comma-separated Bearer keys for ``/v1/admin`` (empty: admin writes are refused)."""
    read_keys: str = ""
    """Comma-separated Bearer keys for the reads: queries, heatmaps, site listings, ``/metrics``
    and the viewer (``app.security``). Empty (the default): reads are open. Admin keys read too."""
    query_rate_limit: str = ""
    """Per-client limit on ``POST /v1/query`` in the ``limits`` notation, e.g. ``20/second`` or
    ``10/second;300/minute`` (every item applies); a client is its read key, else its
    ``client_id``, else its address. Empty (the default): no limit. Per process."""
    cors_origins: str = ""
    """Comma-separated origins that browsers may call the API from (``*``: any); empty: no CORS."""
    drain_s: float = Field(3.0, ge=0.0, le=600.0, allow_inf_nan=False)
    """On SIGTERM: seconds the service keeps its port open, answering new requests ``503
    SHUTTING_DOWN`` (``/readyz`` too, so load balancers move away) while in-flight ones finish,
    before it stops accepting connections (``app.drain``). SIGINT (Ctrl-C) skips it."""
    graceful_timeout_s: float = Field(10.0, ge=1.0, le=3600.0, allow_inf_nan=False)
    """After the drain, longest wait for in-flight requests before they are cancelled
    (uvicorn's ``timeout_graceful_shutdown``); drain + this must fit the orchestrator's grace period."""
    limit_concurrency: int = Field(1000, ge=10, le=1_000_000)
    """Most connections plus in-flight requests one process holds; beyond it uvicorn answers 503
    at once (uvicorn's ``limit_concurrency``). Counts slow clients too: keep it well above them."""
    backlog: int = Field(2048, ge=16, le=65535)
    """Listen backlog: connections the kernel queues before the service accepts them."""
    timeout_keep_alive_s: float = Field(5.0, ge=0.5, le=600.0, allow_inf_nan=False)
    """Idle keep-alive connections are closed after this (uvicorn's ``timeout_keep_alive``)."""
    host: str = "127.0.0.1"
    """Interface the HTTP server binds to."""
    port: int = Field(8000, ge=1, le=65535)
    """HTTP port."""
    viewer: bool = True
    """Start the viser 3D viewer beside the API (when the ``web`` package is present)."""
    viewer_port: int = Field(8080, ge=0, le=65535)
    """Port of the viser viewer (0: any free port)."""
    viewer_live_keep: int = Field(50, ge=1, le=1000)
    """Fleet queries the viewer keeps in its shared live list (newest first)."""
    device: str = "cpu"
    """Torch device for fields and encoders: ``cpu``, ``cuda``, ``cuda:N`` or ``mps``."""
    torch_threads: int | None = Field(None, ge=0, le=1024)
    """Torch intra-op threads once the service is ready (``lamp serve --threads``). Unset: a
    bounded default, ``min(available cores, 2)`` (``lamp_core.threads``): queries are small
    and several run at once, so more threads thrash. 0 leaves torch's own setting. The demo
    build at start-up runs before this is applied, with torch's setting at start-up."""
    workers: int = Field(1, ge=1, le=64)
    """Worker processes answering on the one port (``lamp serve --workers``; see
    ``app.workers``): each is a full service on the same data dir and database, only the
    first runs the viewer. One process uses about one core at most; more workers use more
    cores and memory. Not given, ``lamp serve`` picks it from the cores and the memory
    (``app.workers.default_workers``); 1 for a service built in-process."""
    map_memory_mb: int | None = Field(None, ge=1, le=1 << 22)
    """Memory budget of the resident level maps, per process (MiB; ``app.registry``). Unset: every
    served level stays in memory. Set: levels load on first use and the least recently used are
    evicted when the resident ones exceed it."""
    map_level_overhead_mb: float = Field(3.5, ge=0.0, le=1024.0, allow_inf_nan=False)
    """What each resident level costs the process beyond the arrays its map counts (MiB), added to
    every level's bytes under ``map_memory_mb``: Python objects, the allocator's slack and the
    service's own state of the level. Measured with 50 campus levels in one server
    (``benchmarks/bench_many_sites.py``): their RSS grew 2.75 MiB a level beyond their count with all
    resident (``many_sites_campus_50_arena2.md``), 3.26 MiB with evictions and loads on use
    (``many_sites_campus_50_overhead3.md``)."""
    map_load_wait_s: float = Field(10.0, ge=0.0, le=600.0, allow_inf_nan=False)
    """How long a request for an evicted level waits for its load; a longer load answers ``503
    MAP_LOADING`` with ``Retry-After`` while it goes on."""
    worker_slot: int | None = Field(None, ge=0, le=63)
    """Set by ``lamp serve --workers`` in each worker process (its slot, 0 runs the viewer);
    None in a single-process service. Not a setting to give."""
    demo_preset: str = "small"
    """Simulated site built and served when the data dir holds no map: ``tiny``, ``small``,
    ``campus``, ``building`` (3 levels, a lift and stairs: queries search every level) or
    ``none``. The demo's sensor is simulated (see docs/api.md)."""
    demo_seed: int = Field(0, ge=0)
    """Seed of the simulated demo site."""
    max_text_length: int = Field(DEFAULT_MAX_TEXT_LENGTH, ge=1, le=100_000)
    """Longest accepted goal text (characters)."""
    max_body_bytes: int = Field(1 << 20, ge=1024)
    """Largest accepted request body outside admin uploads (bytes)."""
    max_upload_bytes: int = Field(1 << 30, ge=1024)
    """Largest accepted admin upload (bundle archive, bytes); also caps the extracted size."""
    max_top_k: int = Field(50, ge=1, le=10_000)
    """Largest ``options.top_k`` a query may ask for."""
    max_start_distance_m: float = Field(DEFAULT_MAX_START_DISTANCE_M, gt=0, le=100_000)
    """Default of ``options.max_start_distance_m``: a start farther (m, in the floor plane) from
    every graph node of its level is refused with ``START_OFF_MAP``."""
    max_heatmap_cells: int = Field(40_000, ge=16, le=4_000_000)
    """Most cells a heatmap may have (the grid is coarsened to fit)."""
    heatmap_max_bytes: int = Field(64 << 20, ge=1 << 16, le=1 << 34)
    """Memory cap of one heatmap request: the field values cached for its grid (cells × 4
    headings × dim × 4 bytes); the grid is coarsened until they fit."""
    heatmap_cache_bytes: int = Field(160 << 20, ge=1 << 16, le=1 << 36)
    """Heatmap grids kept per map (bytes; least recently used evicted). Must be >= LAMP_HEATMAP_MAX_BYTES."""
    heatmap_concurrency: int = Field(2, ge=1, le=64)
    """Heatmaps computed at once; more concurrent requests get 503 HEATMAP_BUSY with Retry-After."""
    batch_max_size: int = Field(16, ge=1, le=1024)
    """Most queries answered in one batch (``app.batcher``); 1 answers every query alone."""
    batch_wait_ms: float = Field(2.0, ge=0.0, le=1000.0, allow_inf_nan=False)
    """Longest a query waits for others to join its batch (ms); a lone query pays at most this."""
    batch_workers: int = Field(1, ge=1, le=64)
    """Threads answering batches (each uses LAMP_TORCH_THREADS torch threads)."""
    allow_random_weights: bool = False
    """Accept bundles marked ``random_weights`` (test-only open_clip weights). Never in production."""
    log_level: str = "info"
    """Python logging level of the service: debug, info, warning, error."""
    log_format: str = "text"
    """``text`` (one readable line a record) or ``json`` (one JSON object a line, for log shippers)."""

    # ------------------------------------------------------------------ validators
    @field_validator("device")
    @classmethod
    def _device(cls, v: str) -> str:
        v = v.strip()
        if not _DEVICE_RE.match(v):
            raise ValueError("must be 'cpu', 'cuda', 'cuda:N' or 'mps'")
        return v

    @field_validator("demo_preset")
    @classmethod
    def _preset(cls, v: str) -> str:
        v = v.strip().lower()
        if v not in DEMO_PRESETS + ("none",):
            raise ValueError(f"must be one of {', '.join(DEMO_PRESETS + ('none',))}")
        return v

    @field_validator("log_level")
    @classmethod
    def _log_level(cls, v: str) -> str:
        v = v.strip().lower()
        if v not in ("debug", "info", "warning", "error", "critical"):
            raise ValueError("must be debug, info, warning, error or critical")
        return v

    @field_validator("log_format")
    @classmethod
    def _log_format(cls, v: str) -> str:
        v = v.strip().lower()
        if v not in ("text", "json"):
            raise ValueError("must be text or json")
        return v

    @field_validator("admin_keys", "read_keys")
    @classmethod
    def _keys(cls, v: str) -> str:
        keys = [k.strip() for k in v.split(",") if k.strip()]
        for k in keys:
            if len(k) < 16:
                raise ValueError("every key must be at least 16 characters long")
            if any(c.isspace() for c in k) or not k.isprintable():
                raise ValueError("keys must be printable and contain no whitespace")
        return ",".join(keys)

    @field_validator("query_rate_limit")
    @classmethod
    def _rate(cls, v: str) -> str:
        v = v.strip()
        if v:
            parse_rate_limit(v)  # ValueError naming the item
        return v

    @field_validator("cors_origins")
    @classmethod
    def _origins(cls, v: str) -> str:
        origins = [o.strip().rstrip("/") for o in v.split(",") if o.strip()]
        for o in origins:
            if o != "*" and not re.match(r"^https?://[^/\s]+$", o):
                raise ValueError(f"{o!r} is not an origin: '*' or scheme://host[:port]")
        return ",".join(origins)

    @field_validator("database_url")
    @classmethod
    def _db_url(cls, v: str | None) -> str | None:
        if v is None or not v.strip():
            return None
        from sqlalchemy.engine import make_url
        from sqlalchemy.exc import ArgumentError

        try:
            make_url(v.strip())
        except ArgumentError as e:
            raise ValueError(f"not a SQLAlchemy URL ({e})") from None
        return v.strip()

    @model_validator(mode="after")
    def _ports_differ(self) -> "Settings":
        if self.viewer and self.viewer_port and self.viewer_port == self.port:
            raise ValueError(f"LAMP_VIEWER_PORT ({self.viewer_port}) must differ from LAMP_PORT ({self.port})")
        if self.heatmap_cache_bytes < self.heatmap_max_bytes:
            raise ValueError(f"LAMP_HEATMAP_CACHE_BYTES ({self.heatmap_cache_bytes}) must be >= "
                             f"LAMP_HEATMAP_MAX_BYTES ({self.heatmap_max_bytes}): one grid must fit")
        return self

    # ------------------------------------------------------------------ derived
    @property
    def resolved_torch_threads(self) -> int:
        """``torch_threads``, or the service's default when unset (0: leave torch alone)."""
        from lamp_core.threads import default_threads

        from lamp_core.threads import available_cores

        if self.torch_threads is not None:
            return self.torch_threads
        # Workers share the cores: each gets its share (at least one thread).
        return default_threads("serve", max(1, available_cores() // self.workers))

    @property
    def admin_key_list(self) -> list[str]:
        """The admin keys, split."""
        return [k for k in self.admin_keys.split(",") if k]

    @property
    def read_key_list(self) -> list[str]:
        """The read keys, split (empty: reads are open)."""
        return [k for k in self.read_keys.split(",") if k]

    @property
    def cors_origin_list(self) -> list[str]:
        return [o for o in self.cors_origins.split(",") if o]

    @property
    def resolved_data_dir(self) -> Path:
        """Absolute data directory (symlinks resolved)."""
        return self.data_dir.expanduser().resolve()

    @property
    def sqlalchemy_url(self) -> str:
        """The database URL, defaulting to a SQLite file inside the data dir."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{self.resolved_data_dir / 'lamp.db'}"

    @property
    def maps_dir(self) -> Path:
        """Managed storage of imported bundles: ``<data_dir>/maps/<site>/<level>/v<version>``."""
        return self.resolved_data_dir / "maps"

    @property
    def demo_dir(self) -> Path:
        """Cache of simulated demo sites: ``<data_dir>/demo/<preset>-seed<seed>``."""
        return self.resolved_data_dir / "demo"


def parse_rate_limit(spec: str):
    """``limits`` items of a ``LAMP_QUERY_RATE_LIMIT`` value; ValueError naming what is wrong."""
    from limits import parse_many

    try:
        items = parse_many(spec)
    except ValueError as e:
        raise ValueError(f"not a rate limit ({e}); write e.g. '20/second' or '10/second;300/minute'") from None
    if not items:
        raise ValueError("no rate limit given; write e.g. '20/second'")
    return items


def load_settings(**overrides: Any) -> Settings:
    """Read the environment (plus keyword overrides); raise :class:`SettingsError` naming
    every bad ``LAMP_*`` variable and its value."""
    try:
        return Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as e:
        raise SettingsError(format_validation_error(e)) from None


_SECRET_FIELDS = {"admin_keys", "read_keys", "database_url"}


def format_validation_error(e: ValidationError) -> str:
    parts = []
    for err in e.errors():
        loc = [str(x) for x in err.get("loc", ())]
        name = f"{ENV_PREFIX}{loc[0].upper()}" if loc else "settings"
        value = err.get("input")
        if loc and loc[0] in _SECRET_FIELDS:
            value = "<redacted>"
        msg = err.get("msg", "invalid").removeprefix("Value error, ")
        if loc:
            parts.append(f"{name}={value!r}: {msg}")
        else:
            parts.append(msg)
    return "invalid service settings: " + "; ".join(parts)
