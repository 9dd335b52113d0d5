"""Load-time caches written once beside a bundle and memory-mapped read-only by every process.

What a level derives from its bundle when it loads (the coarse stage's index of the field's outputs,
:mod:`lamp_core.coarse_index`) is the same in every worker that loads it. Each is written once, as
one file ``.<kind>-<key>.lampcache`` in the bundle's directory, atomically
(:func:`lamp_core.fsio.atomic_write_bytes`), and every process maps it read-only: the page cache then
holds one copy for N workers.

Arrays named *lazy* (``lazy=`` of :func:`read` / :func:`load_or_build`) are not mapped: they are read
row by row from the file when asked (:class:`FileRows`, ``os.pread``), so they cost the process no
resident memory; the kernel's page cache holds the rows read (one copy for every process, and
reclaimable). The coarse index keeps its exact rows this way (:mod:`lamp_core.coarse_index`).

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

Expect = dict[str, tuple["str | tuple[str, ...]", tuple[int, ...]]]
"""Expected ``{name: (dtype string, shape)}`` of a cache's arrays: a tuple of dtype strings allows any
of them, a dimension of -1 any length."""


def conforms(got: dict[str, tuple[str, tuple[int, ...]]], expect: Expect) -> bool:
    """Whether arrays of ``{name: (dtype string, shape)}`` are what ``expect`` allows."""
    if set(got) != set(expect):
        return False
    for name, (dt, shape) in expect.items():
        gdt, gshape = got[name]
        if gdt not in {np.dtype(d).str for d in ((dt,) if isinstance(dt, str) else dt)}:
            return False
        if len(gshape) != len(shape) or any(w not in (-1, g) for g, w in zip(gshape, shape)):
            return False
    return True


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


class FileRows:
    """A lazy array of a cache file: rows ``[n, ...]`` read from the file when asked (``os.pread``),
    never mapped. The descriptor stays open for the object's life (``pread`` takes no file position,
    so forked processes may share it)."""

    def __init__(self, fd: int, offset: int, dtype: np.dtype, shape: tuple[int, ...]):
        self._fd, self.offset, self.dtype, self.shape = fd, int(offset), np.dtype(dtype), tuple(shape)
        self.row_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def nbytes_on_disk(self) -> int:
        return self.shape[0] * self.row_bytes

    def take(self, rows: np.ndarray) -> np.ndarray:
        """Rows ``rows`` (any order, repeats allowed) as a new array ``[len(rows), ...]``: one read per
        run of consecutive rows."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if len(rows) and (rows.min() < 0 or rows.max() >= self.shape[0]):
            raise IndexError(f"rows outside [0, {self.shape[0]})")
        uniq, inv = np.unique(rows, return_inverse=True)
        buf = bytearray(len(uniq) * self.row_bytes)
        view = memoryview(buf)
        cut = np.flatnonzero(np.diff(uniq) != 1) + 1
        for lo, hi in zip(np.concatenate([[0], cut]), np.concatenate([cut, [len(uniq)]])):
            want = (hi - lo) * self.row_bytes
            got = os.preadv(self._fd, [view[lo * self.row_bytes:hi * self.row_bytes]],
                            self.offset + int(uniq[lo]) * self.row_bytes)
            if got != want:
                raise OSError(f"short read of a cache file ({got} of {want} bytes)")
        view.release()
        out = np.frombuffer(buf, dtype=self.dtype).reshape((len(uniq),) + self.shape[1:])
        return out[inv]

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self) -> None:
        try:
            self.close()
        except OSError:
            pass


def take(a: "np.ndarray | FileRows", rows: np.ndarray) -> np.ndarray:
    """Rows ``rows`` of an array or of a :class:`FileRows` (a copy either way)."""
    return a.take(rows) if isinstance(a, FileRows) else np.asarray(a)[np.asarray(rows, dtype=np.int64)]


def _file_sha256(fd: int, start: int, size: int) -> str:
    """sha256 of ``size`` bytes of ``fd`` from ``start``, read in blocks (not mapped: hashing a lazy
    part leaves no pages resident in this process)."""
    h = hashlib.sha256()
    block = bytearray(1 << 22)
    view = memoryview(block)
    pos, end = start, start + size
    while pos < end:
        n = os.preadv(fd, [view[:min(len(block), end - pos)]], pos)
        if n <= 0:
            break
        h.update(view[:n])
        pos += n
    view.release()
    return h.hexdigest()


def read(path: str | os.PathLike, key: str, expect: Expect, lazy: tuple[str, ...] = ()) -> dict[str, np.ndarray] | None:
    """The arrays of the cache file ``path``, memory-mapped read-only (those named in ``lazy``: as
    :class:`FileRows`), or None (and why, logged) when it is missing, of another key, of other shapes
    or corrupt."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        return None
    try:
        size = os.fstat(fd).st_size
        if size < len(MAGIC) + 8:
            return _stale(path, "truncated")
        head = os.pread(fd, len(MAGIC) + 8, 0)
        if head[:len(MAGIC)] != MAGIC:
            return _stale(path, "not a cache file")
        n = int.from_bytes(head[len(MAGIC):], "little")
        try:
            header = json.loads(os.pread(fd, n, len(MAGIC) + 8))
        except (ValueError, UnicodeDecodeError):
            return _stale(path, "unreadable header")
        if not isinstance(header, dict) or header.get("key") != key:
            return _stale(path, "another key")
        start = -(-(len(MAGIC) + 8 + n) // ALIGN) * ALIGN
        if size != start + int(header.get("data_bytes", -1)):
            return _stale(path, f"size {size} is not the header's")
        metas = {m["name"]: m for m in header.get("arrays", [])}
        got = {k: (m["dtype"], tuple(m["shape"])) for k, m in metas.items()}
        if not conforms(got, expect):
            return _stale(path, f"arrays {got} are not {expect}")
        if _file_sha256(fd, start, size - start) != header.get("data_sha256"):
            return _stale(path, "data hash mismatch")
        mm = mmap.mmap(fd, 0, access=mmap.ACCESS_READ) if set(metas) - set(lazy) else None
        out: dict[str, np.ndarray] = {}
        for k, m in metas.items():
            if k in lazy:
                out[k] = FileRows(os.dup(fd), start + m["offset"], np.dtype(m["dtype"]), tuple(m["shape"]))  # type: ignore[assignment]
                continue
            count = int(np.prod(m["shape"], dtype=np.int64))
            out[k] = np.frombuffer(mm, dtype=np.dtype(m["dtype"]), count=count,  # type: ignore[arg-type]
                                   offset=start + m["offset"]).reshape(m["shape"])
        return out
    finally:
        os.close(fd)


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
                  build: Callable[[], dict[str, np.ndarray]],
                  lazy: tuple[str, ...] = ()) -> tuple[dict[str, np.ndarray], str]:
    """The arrays of cache ``kind``/``key`` in ``directory``: mapped from its file when that is
    valid (``lazy`` ones as :class:`FileRows`), else built by ``build()``, written atomically and
    mapped. Returns ``(arrays, how)`` with ``how`` one of ``"mapped"`` (a valid file), ``"built"``
    (built and written here) or ``"memory"`` (no directory, or it cannot be written: built and held
    in this process, lazy ones too)."""
    if directory is None or not Path(directory).is_dir():
        return _checked(build(), expect), "memory"
    path = cache_path(directory, kind, key)
    got = read(path, key, expect, lazy)
    if got is not None:
        return got, "mapped"
    lock = _lock_dir(Path(directory))
    try:
        got = read(path, key, expect, lazy)  # another process built it while this one waited
        if got is not None:
            return got, "mapped"
        arrays = _checked(build(), expect)
        try:
            atomic_write_bytes(path, encode(key, arrays))
        except OSError as e:
            log.warning("cannot write cache %s (%s); holding it in memory", path, e)
            return arrays, "memory"
        _prune(Path(directory), kind, keep=path)
        got = read(path, key, expect, lazy)
        return (got, "built") if got is not None else (arrays, "memory")
    finally:
        if lock is not None:
            os.close(lock)


def _checked(arrays: dict[str, np.ndarray], expect: Expect) -> dict[str, np.ndarray]:
    got = {k: (np.asarray(a).dtype.str, tuple(np.shape(a))) for k, a in arrays.items()}
    if not conforms(got, expect):
        raise ValueError(f"cache build gave {got}, expected {expect}")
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
