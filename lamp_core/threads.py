"""Torch intra-op threads, chosen on purpose.

On a shared 2-core machine torch's default (one thread per *visible* core, whatever else
runs there) made one build take over 10 minutes instead of about 30 s, and concurrent
queries that each start an OpenMP team thrash. So every entry point (build, serve, bench,
eval) picks its thread count here, in this order:

1. an explicit ``--threads N`` flag,
2. the ``LAMP_TORCH_THREADS`` environment variable,
3. the role's default: the cores this process may run on (``os.sched_getaffinity``) for
   a build or an evaluation; a bounded number for the service and the query CLI, whose
   work comes in many small pieces from several threads.

``0`` (flag or variable) leaves torch's own setting alone. The choice is logged and
returned, so callers can report it (the build report, ``/readyz``, benchmark results).
"""

from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass
from typing import Any, Mapping

from .errors import ConfigError

log = logging.getLogger(__name__)

ENV_VAR = "LAMP_TORCH_THREADS"
ROLES = ("build", "eval", "bench", "serve", "query")
SERVE_MAX_THREADS = 2
"""Upper bound of the default for the service: its queries are small and several run at once."""


@dataclass(frozen=True)
class ThreadChoice:
    threads: int
    """Intra-op threads torch uses (after applying; for ``source == "torch-default"`` torch's own)."""
    source: str
    """Where the number came from: ``flag``, ``env``, ``default`` or ``torch-default`` (0 given)."""
    role: str
    """The entry point that chose it (``build``, ``serve``, ...)."""
    available_cores: int
    """Cores this process may run on (``os.sched_getaffinity``)."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity; ``os.cpu_count()`` where unknown)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _parse(value: Any, where: str) -> int:
    try:
        n = int(str(value).strip())
    except (TypeError, ValueError):
        raise ConfigError(f"{where}={value!r}: expected a whole number of threads (0: torch's default)",
                          pointer=where) from None
    if n < 0 or n > 1024:
        raise ConfigError(f"{where}={value!r}: must be between 0 and 1024", pointer=where)
    return n


def default_threads(role: str, cores: int | None = None) -> int:
    """The role's default thread count on ``cores`` cores (default: this process's)."""
    if role not in ROLES:
        raise ConfigError(f"unknown thread role {role!r}; one of {', '.join(ROLES)}", pointer="role")
    cores = available_cores() if cores is None else cores
    if role in ("serve", "query"):
        return max(1, min(cores, SERVE_MAX_THREADS))
    return cores


def choose_threads(role: str, flag: int | None = None, env: Mapping[str, str] | None = None) -> ThreadChoice:
    """Decide the thread count for ``role`` (flag > ``LAMP_TORCH_THREADS`` > default); applies nothing."""
    env = os.environ if env is None else env
    cores = available_cores()
    if flag is not None:
        n, source = _parse(flag, "--threads"), "flag"
    elif str(env.get(ENV_VAR, "")).strip():
        n, source = _parse(env[ENV_VAR], ENV_VAR), "env"
    else:
        n, source = default_threads(role, cores), "default"
    if n == 0:
        import torch

        return ThreadChoice(torch.get_num_threads(), "torch-default", role, cores)
    return ThreadChoice(n, source, role, cores)


def blas_threads(choice: ThreadChoice) -> int:
    """Threads of the BLAS behind numpy for ``choice``: the same as torch's, except for the service
    and the query CLI, where they are 1. Their numpy products (the coarse stage's scores over every
    node) are small or memory-bound, and a second BLAS thread waking and spinning beside the
    request threads cost CPU: measured on the small site through HTTP, 2 BLAS threads took the
    coarse stage from 1.3 to 16.7 ms and the server from 21 to 49 CPU-ms per query."""
    return 1 if choice.role in ("serve", "query") else choice.threads


def apply_threads(choice: ThreadChoice) -> ThreadChoice:
    """Set torch's intra-op thread count to ``choice`` (process-wide) and numpy's BLAS to
    :func:`blas_threads`, and log both."""
    import torch

    blas = blas_threads(choice)
    if choice.source != "torch-default":
        if torch.get_num_threads() != choice.threads:
            torch.set_num_threads(choice.threads)
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # pragma: no cover - threadpoolctl is a dependency
            pass
        else:
            threadpool_limits(limits=blas, user_api="blas")
    log.info("torch intra-op threads: %d, numpy's BLAS: %d, for %s (%s; %d core(s) available)", choice.threads,
             blas, choice.role, choice.source, choice.available_cores)
    return choice


def set_threads(role: str, flag: int | None = None) -> ThreadChoice:
    """``apply_threads(choose_threads(role, flag))``."""
    return apply_threads(choose_threads(role, flag))
