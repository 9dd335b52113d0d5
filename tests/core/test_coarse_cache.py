import os

import numpy as np
import pytest

from lamp_core import coarse_cache
from lamp_core.planner import Planner, PlannerConfig

RIG4 = [0.0, np.pi / 2, np.pi, 3 * np.pi / 2]


def planner(field, graph, cache_dir, **cfg):
    return Planner(field, graph, config=PlannerConfig(**cfg), rig_offsets=RIG4, coarse_cache_dir=cache_dir)


def cache_files(d):
    return sorted(p for p in os.listdir(d) if p.endswith(".lampcache"))


def test_written_once_then_mapped_read_only(toy_field, toy_graph, tmp_path):
    a = planner(toy_field, toy_graph, tmp_path)
    assert a.index.how == "built" and len(cache_files(tmp_path)) == 1
    assert not [p for p in os.listdir(tmp_path) if ".tmp-" in p]  # the atomic write left no temp file
    b = planner(toy_field, toy_graph, tmp_path)
    assert b.index.how == "mapped" and b.index.key == a.index.key
    for name in ("codes", "scale", "resid", "basis", "kappa0"):
        arr = getattr(b.index, name)
        assert coarse_cache.is_mapped(arr) and not arr.flags.writeable
        np.testing.assert_array_equal(arr, getattr(a.index, name))
    z = np.random.default_rng(0).normal(size=32).astype(np.float32)
    start = toy_graph.poses[0]
    ra, rb = a.query(z, start), b.query(z, start)
    assert ra.goal_node == rb.goal_node and [c.node for c in ra.candidates] == [c.node for c in rb.candidates]


def test_key_follows_content(toy_field, toy_graph, tmp_path):
    a = planner(toy_field, toy_graph, tmp_path)
    b = planner(toy_field, toy_graph, tmp_path, edge_support_m=0.5)  # other support points
    c = planner(toy_field, toy_graph, tmp_path, coarse_sketch_dims=0)  # the exact form
    assert len({a.index.key, b.index.key, c.index.key}) == 3 and len(cache_files(tmp_path)) == 3
    assert c.index.mode == "exact" and coarse_cache.is_mapped(c.index.mu)
    with __import__("torch").no_grad():
        next(toy_field.parameters()).add_(1e-3)  # other weights, same shapes: another key, a rebuild
    d = planner(toy_field, toy_graph, tmp_path)
    assert d.index.how == "built" and d.index.key != a.index.key


@pytest.mark.parametrize("damage", ["flip_data", "truncate", "other_key", "garbage"])
def test_stale_or_corrupt_file_is_rebuilt(toy_field, toy_graph, tmp_path, damage):
    a = planner(toy_field, toy_graph, tmp_path)
    path = coarse_cache.cache_path(tmp_path, "coarse", a.index.key)
    raw = bytearray(path.read_bytes())
    if damage == "flip_data":
        raw[-5] ^= 0xFF
    elif damage == "truncate":
        raw = raw[: len(raw) - 100]
    elif damage == "other_key":
        raw = bytearray(coarse_cache.encode("0" * 64, {k: np.asarray(getattr(a.index, k)) for k in
                                                        ("basis", "codes", "scale", "resid", "kappa0")}))
    else:
        raw = bytearray(b"not a cache file at all")
    codes = np.array(a.index.codes)
    tmp = path.with_name("damaged")
    tmp.write_bytes(bytes(raw))
    os.replace(tmp, path)  # a new file: the pages ``a`` maps stay valid (truncating a mapped file in place would not)
    assert coarse_cache.read(path, a.index.key, {}) is None
    b = planner(toy_field, toy_graph, tmp_path)
    assert b.index.how == "built"
    np.testing.assert_array_equal(b.index.codes, codes)
    assert planner(toy_field, toy_graph, tmp_path).index.how == "mapped"


def test_shape_is_checked_not_only_the_key(tmp_path):
    arrays = {"x": np.arange(6, dtype=np.float32)}
    p = tmp_path / "c.lampcache"
    p.write_bytes(coarse_cache.encode("k", arrays))
    assert coarse_cache.read(p, "k", {"x": ("<f4", (6,))})["x"].tolist() == list(range(6))
    assert coarse_cache.read(p, "k", {"x": ("<f4", (3, 2))}) is None
    assert coarse_cache.read(p, "k", {"x": ("<f8", (6,))}) is None


def test_unwritable_or_absent_directory_holds_the_index_in_memory(toy_field, toy_graph, tmp_path, monkeypatch):
    assert planner(toy_field, toy_graph, None).index.how == "memory"
    assert planner(toy_field, toy_graph, tmp_path / "missing").index.how == "memory"

    def full_disk(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(coarse_cache, "atomic_write_bytes", full_disk)
    p = planner(toy_field, toy_graph, tmp_path)
    assert p.index.how == "memory" and cache_files(tmp_path) == [] and not coarse_cache.is_mapped(p.index.codes)


def test_failed_build_writes_nothing(tmp_path):
    def boom():
        raise RuntimeError("build failed")

    with pytest.raises(RuntimeError):
        coarse_cache.load_or_build(tmp_path, "coarse", "k" * 64, {"x": ("<f4", (2,))}, boom)
    assert os.listdir(tmp_path) == []
    with pytest.raises(ValueError, match="expected"):
        coarse_cache.load_or_build(tmp_path, "coarse", "k" * 64, {"x": ("<f4", (2,))},
                                   lambda: {"x": np.zeros(3, np.float32)})
    assert os.listdir(tmp_path) == []


def test_old_keys_are_pruned(tmp_path):
    for i in range(coarse_cache.KEEP + 3):
        coarse_cache.load_or_build(tmp_path, "coarse", f"{i:02d}" + "0" * 62, {"x": ("<f4", (1,))},
                                   lambda: {"x": np.zeros(1, np.float32)})
    assert len(cache_files(tmp_path)) == coarse_cache.KEEP


def test_lazy_arrays_are_read_from_the_file_not_mapped(tmp_path):
    rows = np.arange(40, dtype=np.float16).reshape(10, 4)
    p = tmp_path / "c.lampcache"
    p.write_bytes(coarse_cache.encode("k", {"x": np.ones(3, np.float32), "rows": rows}))
    got = coarse_cache.read(p, "k", {"x": ("<f4", (3,)), "rows": ("<f2", (10, 4))}, lazy=("rows",))
    lazy = got["rows"]
    assert isinstance(lazy, coarse_cache.FileRows) and coarse_cache.is_mapped(got["x"])
    assert lazy.nbytes_on_disk == rows.nbytes and len(lazy) == 10
    pick = np.array([7, 2, 3, 4, 2, 9])  # any order, repeats, runs
    np.testing.assert_array_equal(lazy.take(pick), rows[pick])
    np.testing.assert_array_equal(coarse_cache.take(rows, pick), rows[pick])
    with pytest.raises(IndexError):
        lazy.take(np.array([10]))
    only_lazy = coarse_cache.read(p, "k", {"x": ("<f4", (3,)), "rows": ("<f2", (10, 4))}, lazy=("x", "rows"))
    assert all(isinstance(a, coarse_cache.FileRows) for a in only_lazy.values())


def test_sketch_reranks_from_the_file_rows_without_the_field(toy_field, toy_graph, tmp_path, monkeypatch):
    a = planner(toy_field, toy_graph, tmp_path)
    ix = a.index
    assert isinstance(ix.rows, coarse_cache.FileRows) and ix.disk_nbytes() == ix.R * ix.dim * 2 + ix.R * 4
    mu, kappa = toy_field.predict(ix.row_poses(np.arange(ix.R)))
    got_mu, got_kappa = ix.exact(np.arange(ix.R))
    np.testing.assert_allclose(got_mu, mu, atol=2e-3)  # fp16 rows
    np.testing.assert_allclose(got_kappa, kappa, rtol=1e-6)
    calls = []
    monkeypatch.setattr(toy_field, "predict", lambda *x, **k: calls.append(1) or (_ for _ in ()).throw(AssertionError))
    z = np.random.default_rng(1).normal(size=32).astype(np.float32)
    res = a.query(z, toy_graph.poses[0])
    assert res.goal_node >= 0 and not calls  # the re-rank read rows; it never ran the field
    monkeypatch.undo()
    m = planner(toy_field, toy_graph, None)  # no cache file: no rows held, the field re-ranks
    assert m.index.how == "memory" and m.index.rows is None and m.index.disk_nbytes() == 0


def test_expected_shapes_may_leave_a_length_open(tmp_path):
    """-1 in an expected shape takes any length; a tuple of dtypes takes any of them."""
    p = tmp_path / "c.lampcache"
    p.write_bytes(coarse_cache.encode("k", {"x": np.zeros((5, 2), np.int8), "y": np.zeros(3, np.uint16)}))
    ok = coarse_cache.read(p, "k", {"x": ("|i1", (-1, 2)), "y": (("<u2", "<i4"), (3,))})
    assert ok is not None and ok["x"].shape == (5, 2)
    assert coarse_cache.read(p, "k", {"x": ("|i1", (-1, 3)), "y": (("<u2", "<i4"), (3,))}) is None
    assert coarse_cache.read(p, "k", {"x": ("|i1", (-1, 2)), "y": ("<i4", (3,))}) is None
    assert coarse_cache.read(p, "k", {"x": ("|i1", (-1, 2))}) is None  # an array the caller does not expect
