"""Atomic file-system writes: the one owner of staging directories, directory swaps and
atomic file writes, and of cleaning up what a crash leaves behind.

Every multi-file output (capture, bundle, the service's managed map copies, the demo cache)
is written into a **staging directory** beside its destination and then swapped in with
:func:`replace_dir`, so a reader sees the old or the new directory, never a half-written one
and never a moment with none. Single files go through :func:`atomic_write_bytes`.

Names tell leftovers apart from outputs: a staging directory of ``out`` is
``.<out.name>.stage-<random>``, a directory swapped out is ``.<out.name>.old-<random>``, a
file being written is ``.<name>.tmp-<random>``. While in use each of them is held under an
``flock`` by its writer, so :func:`remove_leftovers` (run by the service at start-up) removes
only those whose writer is gone (killed, crashed): the kernel drops a dead process's locks.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import fcntl
import logging
import os
import re
import shutil
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

log = logging.getLogger("lamp_core.fsio")

LEFTOVER_RE = re.compile(
    r"^\.(?P<name>.+)\.(?:(?P<tag>stage|old|tmp)-[A-Za-z0-9_-]+"
    r"|(?P<legacy>[a-z0-9_]{8})|(?P<legacy_tag>old|sim|import)-[A-Za-z0-9_-]+)$")
"""Leftover names: ``.<name>.stage-*``, ``.<name>.old-*``, ``.<name>.tmp-*``; and those written
before this module owned staging (``tempfile.mkdtemp(prefix=".<name>.")``: 8 random characters,
and ``.<name>.old-*`` / ``.<name>.sim-*`` / ``.<name>.import-*``)."""


def is_leftover_name(name: str) -> bool:
    """Whether ``name`` is a staging directory, swapped-out directory or temp file of this module."""
    return LEFTOVER_RE.match(name) is not None


# ---------------------------------------------------------------------- locks
def _lock(path: Path, *, blocking: bool = True) -> int | None:
    """Open ``path`` and take an exclusive ``flock`` on it; returns the fd, or None when another
    open file description holds a lock (``blocking=False``) or the path is gone."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    except (FileNotFoundError, NotADirectoryError, PermissionError):
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
    except OSError as e:
        os.close(fd)
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return None
        raise
    return fd


def _unlock(fd: int | None) -> None:
    if fd is not None:
        os.close(fd)  # closing the last fd of the description releases the flock


def in_use(path: Path) -> bool:
    """True while a live process holds the lock of the staging directory / temp file ``path``."""
    fd = _lock(path, blocking=False)
    if fd is None:
        return Path(path).exists() or os.path.islink(path)
    _unlock(fd)
    return False


# ---------------------------------------------------------------------- staging
@contextmanager
def staging_dir(out: str | os.PathLike, *, keep: bool = False) -> Iterator[Path]:
    """A fresh, locked directory ``.<out.name>.stage-<random>`` beside ``out``.

    Write the output into it, then call :func:`replace_dir` (``replace_dir(tmp, out)``) inside
    the ``with`` block. Whatever is still at the staging path when the block ends (an error,
    or no swap) is removed, unless ``keep``.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.stage-", dir=out.parent))
    fd = _lock(tmp)
    try:
        yield tmp
    finally:
        _unlock(fd)
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)


@contextmanager
def scratch_dir(parent: str | os.PathLike, prefix: str) -> Iterator[Path]:
    """A fresh, locked working directory ``<parent>/<prefix><random>``, removed at the end of the
    block (e.g. the service's uploads, ``data/tmp/upload-*``)."""
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    fd = _lock(tmp)
    try:
        yield tmp
    finally:
        _unlock(fd)
        shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------------- swaps
_RENAME_EXCHANGE = 2
_renameat2 = None


def _exchange(a: Path, b: Path) -> bool:
    """Atomically exchange paths ``a`` and ``b`` (Linux ``renameat2(RENAME_EXCHANGE)``); False
    where the system or file system cannot."""
    global _renameat2
    if _renameat2 is None:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            fn = libc.renameat2
            fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
            fn.restype = ctypes.c_int
            _renameat2 = fn
        except (OSError, AttributeError):
            _renameat2 = False
    if not _renameat2:
        return False
    at_fdcwd = -100
    if _renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EPERM):
        return False
    raise OSError(err, os.strerror(err), str(b))


def replace_dir(tmp: str | os.PathLike, out: str | os.PathLike) -> None:
    """Move directory ``tmp`` to ``out`` atomically, replacing an existing ``out``.

    With an existing ``out`` the two are exchanged in one step (``renameat2``), so ``out``
    always exists and is either the old or the new directory; the old one is then removed.
    Where the exchange is not supported the old directory is renamed aside first (a gap of
    one rename). ``tmp`` must be on the file system of ``out`` (stage it beside ``out``).
    """
    tmp, out = Path(tmp), Path(out)
    if not out.exists():
        try:
            os.rename(tmp, out)
            return
        except OSError as e:  # raced with another writer that created ``out``
            if e.errno not in (errno.EEXIST, errno.ENOTEMPTY) or not out.exists():
                raise
    if _exchange(tmp, out):
        old = tmp  # the old directory now lives at the staging path
    else:
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.replace(out, old)
        os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


def remove_dir(path: str | os.PathLike) -> None:
    """Remove directory ``path`` so that it disappears in one step: renamed aside to a leftover
    name first, then deleted (a crash in between leaves only a leftover, never a half-deleted
    ``path``)."""
    path = Path(path)
    if not path.exists():
        return
    aside = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
    os.replace(path, aside)  # a directory may replace an empty directory
    shutil.rmtree(aside, ignore_errors=True)


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (a locked temp file beside it, then ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
            os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


# ---------------------------------------------------------------------- crash clean-up
@dataclass(frozen=True)
class Leftover:
    path: Path
    bytes: int


def _size(path: Path) -> int:
    if path.is_file() and not path.is_symlink():
        return path.stat().st_size
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


def find_leftovers(root: str | os.PathLike, *, max_depth: int = 4,
                   scratch: Iterable[tuple[str | os.PathLike, str]] = ()) -> list[Path]:
    """Leftovers under ``root`` (down to ``max_depth``) whose writer is gone.

    Matches leftover names (:data:`LEFTOVER_RE`) and, for each ``(dir, prefix)`` of
    ``scratch``, every entry of ``dir`` starting with ``prefix``. An entry that a live
    process still holds locked is never returned. Symbolic links are never followed.
    """
    root = Path(root)
    out: list[Path] = []
    seen: set[Path] = set()

    def consider(p: Path) -> None:
        if p in seen or p.is_symlink():
            return
        seen.add(p)
        if not in_use(p):
            out.append(p)

    for d, prefix in scratch:
        d = Path(d)
        if d.is_dir() and not d.is_symlink():
            for p in sorted(d.iterdir()):
                if p.name.startswith(prefix):
                    consider(p)

    def walk(d: Path, depth: int) -> None:
        try:
            entries = sorted(d.iterdir())
        except OSError:
            return
        for p in entries:
            if p.is_symlink():
                continue
            if is_leftover_name(p.name):
                consider(p)
            elif depth < max_depth and p.is_dir():
                walk(p, depth + 1)

    if root.is_dir():
        walk(root, 1)
    return out


def remove_leftovers(paths: Iterable[Path]) -> list[Leftover]:
    """Remove leftovers (re-checking each is not in use); returns what was removed and its size."""
    removed = []
    for p in paths:
        fd = _lock(p, blocking=False)
        if fd is None:
            continue  # gone meanwhile, or taken by a live writer
        try:
            size = _size(p)
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
        except OSError as e:
            log.warning("cannot remove leftover %s: %s", p, e)
            continue
        finally:
            _unlock(fd)
        removed.append(Leftover(p, size))
    return removed
