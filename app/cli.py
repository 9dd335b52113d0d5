"""``lamp serve``: run the HTTP service (one process, or ``--workers N``) with the embedded viewer.

The core CLI (``lamp_core.cli``) loads this through the entry-point group ``lamp.commands``
(``serve = "app.cli:add_serve_subparser"``); ``python -m app serve`` works without it.
"""

from __future__ import annotations

import argparse
import logging
import sys

from .logs import configure_logging
from .settings import SettingsError, load_settings


def add_serve_subparser(subparsers) -> argparse.ArgumentParser:
    """Register ``serve`` on an ``argparse`` sub-parsers object; returns the new parser."""
    p = subparsers.add_parser(
        "serve", help="run the HTTP API (and the 3D viewer); settings also from LAMP_* variables",
        description="Run the LAMP HTTP service. Every option overrides the LAMP_* environment variable "
                    "of the same name. With an empty data dir the simulated demo site "
                    "(LAMP_DEMO_PRESET) is built in the background; /readyz is 503 until it is served.")
    p.add_argument("--host", help="bind address (LAMP_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="HTTP port (LAMP_PORT, default 8000)")
    p.add_argument("--data-dir", help="data directory (LAMP_DATA_DIR, default ./data)")
    p.add_argument("--database-url", help="SQLAlchemy URL (LAMP_DATABASE_URL; default SQLite in the data dir)")
    p.add_argument("--demo-preset", help="tiny | small | campus | none (LAMP_DEMO_PRESET, default small)")
    p.add_argument("--device", help="cpu | cuda | cuda:N | mps (LAMP_DEVICE)")
    p.add_argument("--viewer-port", type=int, help="viser viewer port (LAMP_VIEWER_PORT, default 8080)")
    p.add_argument("--no-viewer", action="store_true", help="do not start the 3D viewer (LAMP_VIEWER=0)")
    p.add_argument("--log-level", help="debug | info | warning | error (LAMP_LOG_LEVEL)")
    p.add_argument("--threads", type=int, help="torch intra-op threads (LAMP_TORCH_THREADS; default "
                                              "min(cores, 2); 0: torch's own)")
    p.add_argument("--workers", type=int, help="worker processes on the one port (LAMP_WORKERS; default: one "
                                              "per core up to 4, fewer when memory is short, 1 on a GPU; "
                                              "see app/workers.py)")
    p.set_defaults(func=run_serve)
    return p


def _overrides(args: argparse.Namespace) -> dict:
    """The settings given on the command line (None: not given)."""
    return dict(host=args.host, port=args.port, data_dir=args.data_dir, database_url=args.database_url,
                demo_preset=args.demo_preset, device=args.device, viewer_port=args.viewer_port,
                viewer=False if args.no_viewer else None, log_level=args.log_level,
                torch_threads=getattr(args, "threads", None), workers=getattr(args, "workers", None))


def run_serve(args: argparse.Namespace) -> int:
    """Run the server until interrupted; returns the exit status (2 on bad settings)."""
    overrides = _overrides(args)
    try:
        settings = load_settings(**overrides)
    except SettingsError as e:
        print(f"lamp serve: {e}", file=sys.stderr)
        return 2
    from .workers import resolve_workers

    configure_logging(settings)
    settings = resolve_workers(settings, given="workers" in settings.model_fields_set)
    overrides["workers"] = settings.workers
    import uvicorn

    # uvicorn's loggers propagate to the root handler (configure_logging: LAMP_LOG_FORMAT); its own
    # access log is off: app.logs writes one with the request id, site and duration.
    common = dict(host=settings.host, port=settings.port, log_level=settings.log_level, access_log=False,
                  log_config=None, **uvicorn_limits(settings))
    if settings.workers > 1:  # uvicorn's supervisor: one socket, N spawned workers (app.workers)
        from .metrics import prepare_multiprocess_dir
        from .workers import export_overrides, serve_workers

        export_overrides(overrides)
        prepare_multiprocess_dir()  # before the workers are spawned: one /metrics scrape covers them all
        configure_logging(settings)
        logging.getLogger("lamp.app").info("starting %d worker processes on %s:%d", settings.workers,
                                           settings.host, settings.port)
        serve_workers(settings, common)  # forked after pre-loading (app.workers)
        return 0
    from .main import create_app

    configure_logging(settings)
    app = create_app(settings)
    uvicorn.run(app, workers=1, **common)
    return 0


def uvicorn_limits(settings) -> dict:
    """uvicorn's limits, set on purpose (docs/operations.md, "Limits"; rehearsed by
    benchmarks/rehearse_slow_clients.py and rehearse_drain.py):

    - ``limit_concurrency`` (``LAMP_LIMIT_CONCURRENCY``, 1000): beyond it uvicorn answers 503 at
      once, but open connections count, slow clients that never finish their headers included;
      too low and a few hundred of them lock every normal client out;
    - ``backlog`` (``LAMP_BACKLOG``, 2048): bursts of new connections queue in the kernel;
    - ``timeout_keep_alive`` (``LAMP_TIMEOUT_KEEP_ALIVE_S``, 5 s): idle connections go;
    - ``h11_max_incomplete_event_size`` 16 KiB: a request line plus headers larger than that is
      refused (httptools, the default parser, has its own limit of the same order); uvicorn has
      no time limit on headers: a proxy in front cuts slow ones (deploy/haproxy.cfg
      ``timeout http-request``);
    - ``timeout_graceful_shutdown`` (``LAMP_GRACEFUL_TIMEOUT_S``, 10 s) after the drain of
      ``app.drain`` (``LAMP_DRAIN_S``)."""
    return dict(limit_concurrency=settings.limit_concurrency, backlog=settings.backlog,
                timeout_keep_alive=max(1, round(settings.timeout_keep_alive_s)),
                h11_max_incomplete_event_size=16 * 1024,
                timeout_graceful_shutdown=max(1, round(settings.graceful_timeout_s)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m app", description="LAMP service")
    sub = parser.add_subparsers(dest="command", required=True)
    add_serve_subparser(sub)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)
