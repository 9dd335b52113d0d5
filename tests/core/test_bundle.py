import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lamp_core.bundle import load_bundle, save_bundle, verify_bundle
from lamp_core.errors import BundleError

META = {"site": "toy", "level": "L1", "elevation": 0.0, "encoder": "test:enc", "embedding_dim": 32}


def test_roundtrip_same_answers(tmp_path, toy_field, toy_graph):
    explicit = np.eye(32, dtype=np.float32)[np.arange(toy_graph.num_nodes) % 32]
    out = save_bundle(tmp_path / "b", meta=META, field=toy_field, graph=toy_graph, explicit=explicit)
    m = load_bundle(out)
    assert (m.site, m.level, m.dim, m.encoder_id) == ("toy", "L1", 32, "test:enc")
    np.testing.assert_allclose(m.graph.poses, toy_graph.poses)
    mu0, k0 = toy_field.predict(toy_graph.poses)
    mu1, k1 = m.node_embeddings()
    # Weights are float16 at rest (lamp_core.field.save_field): answers agree within its stated tolerance.
    assert (mu0 * mu1).sum(1).min() > 0.999
    np.testing.assert_allclose(k1, k0, rtol=2e-2)
    np.testing.assert_array_equal(m.explicit, explicit)
    meta = json.loads((out / "bundle.json").read_text())
    assert meta["format"] == "lamp-bundle/3" and set(meta["files"]) == {"field.safetensors", "graph.npz"}
    assert set(meta["evaluation_files"]) == {"explicit.npy"}


def test_parts_state_bytes_at_rest_and_baseline_is_evaluation_only(tmp_path, toy_field, toy_graph):
    import shutil

    explicit = np.ones((toy_graph.num_nodes, 32), np.float32)
    out = save_bundle(tmp_path / "b", meta=META, field=toy_field, graph=toy_graph, explicit=explicit)
    meta = json.loads((out / "bundle.json").read_text())
    for name, part in meta["parts"].items():
        assert part["bytes"] == (out / name).stat().st_size
    assert meta["parts"]["explicit.npy"]["role"] == "evaluation"
    assert meta["parts"]["field.safetensors"]["role"] == "field"
    assert meta["served_bytes"] == (out / "field.safetensors").stat().st_size + (out / "graph.npz").stat().st_size
    assert load_bundle(out, evaluation=False).explicit is None
    # A served copy holds the files of "files" only: it loads, without the baseline.
    served = tmp_path / "served"
    served.mkdir()
    for name in ["bundle.json", *meta["files"]]:
        shutil.copyfile(out / name, served / name)
    assert load_bundle(served).explicit is None
    # A corrupt evaluation part is caught when evaluation asks for it.
    (out / "explicit.npy").write_bytes(b"x" * 10)
    with pytest.raises(BundleError, match="explicit.npy"):
        load_bundle(out)
    load_bundle(out, evaluation=False)


def test_bundle_listing_the_baseline_under_files_still_loads(tmp_path, toy_field, toy_graph):
    """Bundles written before the baseline became an evaluation part list it under ``files``."""
    explicit = np.ones((toy_graph.num_nodes, 32), np.float32)
    out = save_bundle(tmp_path / "b", meta=META, field=toy_field, graph=toy_graph, explicit=explicit)
    meta = json.loads((out / "bundle.json").read_text())
    meta["files"].update(meta.pop("evaluation_files"))
    for k in ("parts", "served_bytes"):
        meta.pop(k)
    (out / "bundle.json").write_text(json.dumps(meta))
    np.testing.assert_array_equal(load_bundle(out).explicit, explicit)
    assert load_bundle(out, evaluation=False).explicit is None


def test_node_cache_matches_fresh_field_evaluation(tmp_path, toy_field, toy_graph):
    m = load_bundle(save_bundle(tmp_path / "b", meta=META, field=toy_field, graph=toy_graph))
    z = np.random.default_rng(0).normal(size=32).astype(np.float32)
    z /= np.linalg.norm(z)
    sims = []
    assert list(m.planner.heading_offsets) == [0.0]  # no rig recorded: the stored poses only
    for off in m.planner.heading_offsets:
        turned = m.graph.poses.copy()
        R = Rotation.from_euler("z", off)
        turned[:, 3:] = (R * Rotation.from_quat(turned[:, 3:])).as_quat()
        fresh, _ = m.field.predict(turned)
        sims.append(fresh @ z)
    # The coarse index's exact rows are the field's means stored in fp16 (lamp_core.coarse_index): a
    # unit goal's cosine with one is within 2^-11 (fp16's relative rounding) of the float32 field's.
    np.testing.assert_allclose(m.node_similarities(z), np.max(sims, axis=0), atol=2.0 ** -11)


def test_hash_mismatch_refused(tmp_path, toy_field, toy_graph):
    out = save_bundle(tmp_path / "b", meta=META, field=toy_field, graph=toy_graph)
    data = bytearray((out / "graph.npz").read_bytes())
    data[-10] ^= 0xFF
    (out / "graph.npz").write_bytes(bytes(data))
    with pytest.raises(BundleError, match="sha256 mismatch for 'graph.npz'"):
        load_bundle(out)


def test_missing_and_foreign_files(tmp_path, toy_field, toy_graph):
    out = save_bundle(tmp_path / "b", meta=META, field=toy_field, graph=toy_graph)
    (out / "field.safetensors").unlink()
    with pytest.raises(BundleError, match="missing file 'field.safetensors'"):
        verify_bundle(out)
    with pytest.raises(BundleError, match="not a map bundle"):
        load_bundle(tmp_path)
    with pytest.raises(BundleError, match="lacks 'encoder'"):
        save_bundle(tmp_path / "c", meta={"site": "x", "level": "L1", "embedding_dim": 32},
                    field=toy_field, graph=toy_graph)


def test_save_is_atomic_replace(tmp_path, toy_field, toy_graph):
    out = save_bundle(tmp_path / "b", meta=META, field=toy_field, graph=toy_graph)
    first = json.loads((out / "bundle.json").read_text())["map_id"]
    out = save_bundle(tmp_path / "b", meta=META, field=toy_field, graph=toy_graph)
    second = json.loads((out / "bundle.json").read_text())["map_id"]
    assert first != second
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]  # no temp dirs left behind


def test_heatmap_shape_and_values(tmp_path, toy_field, toy_graph):
    m = load_bundle(save_bundle(tmp_path / "b", meta=META, field=toy_field, graph=toy_graph))
    z = np.ones(32, np.float32)
    h = m.similarity_grid(z, resolution=1.0)
    assert h.sims.shape == (len(h.ys), len(h.xs))
    assert np.all(np.abs(h.sims) <= 1 + 1e-5)
    small = m.similarity_grid(z, resolution=0.1, max_cells=100)
    assert small.sims.size <= 100 and small.resolution > 0.1
