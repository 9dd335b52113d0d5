"""Load-time caches written once beside a bundle and memory-mapped read-only by every process.

What a level derives from its bundle when it loads (the coarse stage's index of the field's outputs,
:mod:`lamp_core.coarse_index`) is the same in every worker that loads it. Each is written once, as
one file ``.<kind>-<key>.lampcache`` in the bundle's directory, atomically
(:func:`lamp_core.fsio.atomic_write_bytes`), and every process maps it read-only: the page cache then
holds one copy for N workers.

A file is never trusted blindly. Its header names the format, the **key** (a sha256 of everything
the content derives from: the field's weights, the graph's arrays and the settings, never a path)
and every array's dtype, shape and offset, and carries the sha256 of the data. A file whose key,
shapes, size or data hash does not match is stale or corrupt: it is rebuilt and replaced. Builds of
one directory are serialised with an ``flock`` on the directory, so N workers starting together
build once. Where the directory cannot be written the arrays are built and held in memory.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import mmap
import os
from pathlib import Path
from typing import Callable

import numpy as np

from .fsio import atomic_write_bytes

log = logging.getLogger("lamp_core.coarse_cache")

MAGIC = b"LAMPCACHE/1\n"
"""First bytes of a cache file; then the header's length (8 bytes, little endian), the JSON header,
padding to :data:`ALIGN`, the arrays (each at an :data:`ALIGN`-aligned offset)."""
ALIGN = 64
KEEP = 4
"""Cache files of one kind kept per directory (the newest); older keys are removed on a write."""

Expect = dict[str, tuple[str, tuple[int, ...]]]
"""Expected ``{name: (dtype string, shape)}`` of a cache's arrays."""


def content_key(*parts: object) -> str:
    """sha256 over ``parts``: numpy arrays by dtype, shape and bytes; anything else by its JSON."""
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            a = np.ascontiguousarray(p)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.reshape(-1).view(np.uint8))  # also for empty arrays (a graph without edges)
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
        h.update(b"\x00")
    return h.hexdigest()


def cache_path(directory: str | os.PathLike, kind: str, key: str) -> Path:
    return Path(directory) / f".{kind}-{key[:32]}.lampcache"


def encode(key: str, arrays: dict[str, np.ndarray]) -> bytes:
    """The bytes of a cache file holding ``arrays`` under ``key``."""
    metas, blobs, off = [], [], 0
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        off = -(-off // ALIGN) * ALIGN
        metas.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": off, "nbytes": a.nbytes})
        blobs.append((off, a.tobytes()))
        off += a.nbytes
    data = bytearray(off)
    for o, b in blobs:
        data[o:o + len(b)] = b
    header = json.dumps({"key": key, "arrays": metas, "data_bytes": off,
                         "data_sha256": hashlib.sha256(data).hexdigest()}).encode()
    start = -(-(len(MAGIC) + 8 + len(header)) // ALIGN) * ALIGN
    head = MAGIC + len(header).to_bytes(8, "little") + header
    return head + b"\x00" * (start - len(head)) + bytes(data)


def read(path: str | os.PathLike, key: str, expect: Expect) -> dict[str, np.ndarray] | None:
    """The arrays of the cache file ``path``, memory-mapped read-only, or None (and why, logged) when
    it is missing, of another key, of other shapes or corrupt."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        return None
    try:
        size = os.fstat(fd).st_size
        if size < len(MAGIC) + 8:
            return _stale(path, "truncated")
        mm = mmap.mmap(fd, 0, access=mmap.ACCESS_READ)
    finally:
        os.close(fd)
    if mm[:len(MAGIC)] != MAGIC:
        return _stale(path, "not a cache file")
    n = int.from_bytes(mm[len(MAGIC):len(MAGIC) + 8], "little")
    try:
        header = json.loads(bytes(mm[len(MAGIC) + 8:len(MAGIC) + 8 + n]))
    except (ValueError, UnicodeDecodeError):
        return _stale(path, "unreadable header")
    if header.get("key") != key:
        return _stale(path, "another key")
    start = -(-(len(MAGIC) + 8 + n) // ALIGN) * ALIGN
    if size != start + int(header.get("data_bytes", -1)):
        return _stale(path, f"size {size} is not the header's")
    metas = {m["name"]: m for m in header.get("arrays", [])}
    want = {k: (np.dtype(d).str, tuple(s)) for k, (d, s) in expect.items()}
    got = {k: (m["dtype"], tuple(m["shape"])) for k, m in metas.items()}
    if got != want:
        return _stale(path, f"arrays {got} are not {want}")
    data = memoryview(mm)[start:]
    if hashlib.sha256(data).hexdigest() != header.get("data_sha256"):
        data.release()
        return _stale(path, "data hash mismatch")
    data.release()
    out: dict[str, np.ndarray] = {}
    for k, m in metas.items():
        count = int(np.prod(m["shape"], dtype=np.int64))
        out[k] = np.frombuffer(mm, dtype=np.dtype(m["dtype"]), count=count, offset=start + m["offset"]).reshape(m["shape"])
    return out


def _stale(path: Path, why: str) -> dict[str, np.ndarray] | None:
    log.warning("cache %s is stale or corrupt (%s); rebuilding", path, why)
    return None


def is_mapped(a: np.ndarray) -> bool:
    """Whether ``a`` lives in a memory-mapped cache file (shared by the processes that map it)."""
    base: object = a
    while isinstance(base, np.ndarray):
        base = base.base
    if isinstance(base, memoryview):
        base = base.obj
    return isinstance(base, mmap.mmap)


def load_or_build(directory: str | os.PathLike | None, kind: str, key: str, expect: Expect,
                  build: Callable[[], dict[str, np.ndarray]]) -> tuple[dict[str, np.ndarray], str]:
    """The arrays of cache ``kind``/``key`` in ``directory``: mapped from its file when that is
    valid, else built by ``build()``, written atomically and mapped. Returns ``(arrays, how)`` with
    ``how`` one of ``"mapped"`` (a valid file), ``"built"`` (built and written here) or ``"memory"``
    (no directory, or it cannot be written: built and held in this process)."""
    if directory is None or not Path(directory).is_dir():
        return _checked(build(), expect), "memory"
    path = cache_path(directory, kind, key)
    got = read(path, key, expect)
    if got is not None:
        return got, "mapped"
    lock = _lock_dir(Path(directory))
    try:
        got = read(path, key, expect)  # another process built it while this one waited
        if got is not None:
            return got, "mapped"
        arrays = _checked(build(), expect)
        try:
            atomic_write_bytes(path, encode(key, arrays))
        except OSError as e:
            log.warning("cannot write cache %s (%s); holding it in memory", path, e)
            return arrays, "memory"
        _prune(Path(directory), kind, keep=path)
        got = read(path, key, expect)
        return (got, "built") if got is not None else (arrays, "memory")
    finally:
        if lock is not None:
            os.close(lock)


def _checked(arrays: dict[str, np.ndarray], expect: Expect) -> dict[str, np.ndarray]:
    got = {k: (np.asarray(a).dtype.str, tuple(np.shape(a))) for k, a in arrays.items()}
    want = {k: (np.dtype(d).str, tuple(s)) for k, (d, s) in expect.items()}
    if got != want:
        raise ValueError(f"cache build gave {got}, expected {want}")
    return arrays


def _lock_dir(directory: Path) -> int | None:
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
    except OSError:
        os.close(fd)
        return None
    return fd


def _prune(directory: Path, kind: str, keep: Path) -> None:
    """Remove all but the :data:`KEEP` newest cache files of ``kind`` (never ``keep``)."""
    files = sorted(directory.glob(f".{kind}-*.lampcache"), key=lambda p: p.stat().st_mtime, reverse=True)
    for p in [f for f in files if f != keep][KEEP - 1:]:
        try:
            p.unlink()
        except OSError:
            pass
