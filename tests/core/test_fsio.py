"""lamp_core.fsio: atomic directory swaps, locked staging directories, atomic file writes and
the crash clean-up that removes only what no live writer holds."""

from __future__ import annotations

import os
import threading

import pytest

from lamp_core import fsio


def _make(d, files: dict[str, bytes]):
    d.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (d / name).write_bytes(data)
    return d


def test_replace_dir_new_and_existing(tmp_path):
    out = tmp_path / "out"
    with fsio.staging_dir(out) as tmp:
        _make(tmp, {"a": b"1"})
        fsio.replace_dir(tmp, out)
    assert (out / "a").read_bytes() == b"1"
    with fsio.staging_dir(out) as tmp:
        _make(tmp, {"b": b"2"})
        fsio.replace_dir(tmp, out)
    assert sorted(p.name for p in out.iterdir()) == ["b"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging or old dir left


@pytest.mark.parametrize("exchange", [True, False])
def test_replace_dir_never_leaves_a_moment_without_the_directory(tmp_path, monkeypatch, exchange):
    """A reader polling during 100 swaps always finds a complete directory (exchange); the
    fallback (rename aside) still never shows a half-written one."""
    if not exchange:
        monkeypatch.setattr(fsio, "_exchange", lambda a, b: False)
    out = tmp_path / "out"
    with fsio.staging_dir(out) as tmp:
        _make(tmp, {"data": b"v0"})
        fsio.replace_dir(tmp, out)
    stop, missing, seen = threading.Event(), [0], set()

    def reader():
        while not stop.is_set():
            try:
                seen.add((out / "data").read_bytes())
            except FileNotFoundError:
                missing[0] += 1

    t = threading.Thread(target=reader)
    t.start()
    try:
        for i in range(1, 101):
            with fsio.staging_dir(out) as tmp:
                _make(tmp, {"data": f"v{i}".encode()})
                fsio.replace_dir(tmp, out)
    finally:
        stop.set()
        t.join()
    assert (out / "data").read_bytes() == b"v100"
    assert seen <= {f"v{i}".encode() for i in range(101)}
    if exchange:
        assert missing[0] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_staging_dir_is_locked_while_in_use_and_removed_on_error(tmp_path):
    out = tmp_path / "bundle"
    with pytest.raises(RuntimeError):
        with fsio.staging_dir(out) as tmp:
            _make(tmp, {"x": b"partial"})
            assert fsio.in_use(tmp) and fsio.is_leftover_name(tmp.name)
            assert fsio.find_leftovers(tmp_path) == []
            raise RuntimeError("build failed")
    assert not tmp.exists() and not out.exists()


def test_remove_dir_and_atomic_write(tmp_path):
    d = _make(tmp_path / "v3", {"f": b"x" * 10})
    fsio.remove_dir(d)
    assert list(tmp_path.iterdir()) == []
    p = fsio.atomic_write_bytes(tmp_path / "sub" / "a.bin", b"hello")
    assert p.read_bytes() == b"hello" and os.listdir(tmp_path / "sub") == ["a.bin"]
    fsio.atomic_write_text(p, "again")
    assert p.read_text() == "again" and os.listdir(tmp_path / "sub") == ["a.bin"]


@pytest.mark.parametrize("name,leftover", [
    (".v2.stage-k3j_x9", True), (".v2.old-abc123", True), (".graph.npz.tmp-1a2b", True),
    (".bundle.k2j4h5g6", True), (".tiny-seed0.q1w2e3r4", True), (".capture.sim-zz", True),
    (".out.import-ab", True),
    ("v2", False), (".lamp-cache", False), ("bundle", False), (".hidden", False), ("upload-abc", False),
    (".v2.stage", False), ("..v2", False),
])
def test_leftover_names(name, leftover):
    assert fsio.is_leftover_name(name) is leftover


def test_find_and_remove_leftovers_keeps_everything_valid_or_live(tmp_path):
    root = tmp_path / "data"
    level = root / "maps" / "site" / "L1"
    _make(level / "v1", {"bundle.json": b"{}"})
    _make(level / "v2", {"bundle.json": b"{}"})
    dead = [_make(level / ".v3.stage-dead01", {"field.safetensors": b"0" * 1000}),
            _make(level / ".v1.old-dead02", {"bundle.json": b"{}"}),
            _make(level / ".v3.abcdefgh", {"x": b"legacy"}),
            _make(root / "demo" / ".tiny-seed0.stage-dead03" / "bundles" / ".L1.stage-inner", {"f": b"1"}).parents[1],
            _make(root / "tmp" / "upload-dead04", {"spool": b"1" * 5000})]
    (level / ".bundle.json.tmp-dead05").write_bytes(b"{")
    dead.append(level / ".bundle.json.tmp-dead05")
    _make(root / "demo" / "tiny-seed0", {"demo.json": b"{}"})
    _make(root / "tmp" / "not-an-upload", {"keep": b"1"})
    target = _make(tmp_path / "elsewhere" / ".x.stage-link", {"precious": b"1"})
    (level / ".v9.stage-link").symlink_to(target)
    with fsio.staging_dir(level / "v3") as live_stage, fsio.scratch_dir(root / "tmp", "upload-") as live_upload:
        _make(live_stage, {"bundle.json": b"{}"})
        (live_upload / "spool").write_bytes(b"in flight")
        found = fsio.find_leftovers(root, scratch=[(root / "tmp", "upload-")])
        assert sorted(found) == sorted(dead)
        removed = fsio.remove_leftovers(found)
        assert sorted(r.path for r in removed) == sorted(dead)
        assert sum(r.bytes for r in removed) == 1000 + 2 + 6 + 1 + 5000 + 1
        assert live_stage.is_dir() and (live_upload / "spool").is_file()
    for p in dead:
        assert not p.exists()
    for keep in (level / "v1", level / "v2", root / "demo" / "tiny-seed0", root / "tmp" / "not-an-upload",
                 target / "precious"):
        assert keep.exists(), keep
    assert (level / ".v9.stage-link").is_symlink()  # links are never followed nor removed


def test_a_dead_writers_lock_is_released(tmp_path):
    """The lock is the writer process's: once it dies (here: a child killed with SIGKILL while
    it holds a staging dir), the leftover is found."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "bundle"
    code = ("import sys, time; from pathlib import Path; from lamp_core import fsio\n"
            "with fsio.staging_dir(Path(sys.argv[1])) as t:\n"
            "    (t / 'part').write_bytes(b'x'); print(t, flush=True); time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        stage = proc.stdout.readline().strip()
        assert stage and fsio.in_use(__import__("pathlib").Path(stage))
        assert fsio.find_leftovers(tmp_path) == []
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    deadline = time.monotonic() + 5
    while fsio.find_leftovers(tmp_path) == [] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert [p.name for p in fsio.find_leftovers(tmp_path)] == [os.path.basename(stage)]
