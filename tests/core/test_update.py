"""Map updates (lamp_core.update): replay, change wins, lineage, refusals."""

from __future__ import annotations

import json
from dataclasses import replace
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
import torch

from lamp_core.bundle import bundle_digest, load_bundle, read_meta
from lamp_core.capture import read_capture
from lamp_core.graphmerge import UpdateError
from lamp_core.replay import REPLAY_FILE, load_replay, replay_poses
from lamp_core.update import UpdateConfig, _finetune, capture_digest, replay_loss, replay_weights, update_map


@pytest.fixture(scope="module")
def changed_tiny(tmp_path_factory):
    """The tiny site, its map, and the map updated with a revisit after objects moved (slow: one tiny
    scenario, one build, one update)."""
    from lamp_core.build import BuildConfig, build_map
    from lamp_core.sim.scenario import ScenarioConfig, write_scenario

    root = tmp_path_factory.mktemp("update")
    sc = write_scenario(root / "sc", "tiny", 0,
                        scenario=ScenarioConfig(kind="change", revisit_fraction=1.0, moved=2, removed=1, added=1))
    build_map(read_capture(sc / "original"), BuildConfig.preset("tiny"), root / "before", progress=False)
    _, report = update_map(root / "before", read_capture(sc / "update"), root / "after")
    return {"root": root, "sc": sc, "scenario": json.loads((sc / "scenario.json").read_text()),
            "truth": json.loads((sc / "original" / "truth.json").read_text()), "report": report}


def _answers(bundle: Path, objects: list[dict], truth: dict) -> np.ndarray:
    """``[Q, 2]`` goal xy of every phrasing of ``objects`` from the truth's first three starts."""
    from lamp_core.encoders import get_encoder
    from lamp_core.evaluate import truth_starts

    m = load_bundle(bundle, evaluation=False)
    enc = get_encoder(m.encoder_id)
    _, starts = truth_starts(truth, 3)
    return np.array([m.query(enc.embed_text([q])[0], sp).goal_pose[:2]
                     for o in objects for q in o["queries"][:2] for sp in starts])


@pytest.mark.slow
def test_a_moved_object_is_found_at_its_new_place_after_an_update(changed_tiny):
    moved = changed_tiny["scenario"]["changes"]["moved"]
    assert moved, "the scenario moved nothing"
    R = changed_tiny["truth"]["success_radius_m"]
    for o in moved:
        new, old = np.asarray(o["to"][:2]), np.asarray(o["from"][:2])
        before = _answers(changed_tiny["root"] / "before", [o], changed_tiny["truth"])
        after = _answers(changed_tiny["root"] / "after", [o], changed_tiny["truth"])
        at_new = np.linalg.norm(after - new, axis=1) <= R
        at_old_after = np.linalg.norm(after - old, axis=1) <= R
        at_old_before = np.linalg.norm(before - old, axis=1) <= R
        at_new_before = np.linalg.norm(before - new, axis=1) <= R
        # The update put the answers at the new place, more of them than the old map had there: a wrong answer of the
        # old map may land within R of the new place by chance (it did once: 'travel bag' 5.8 m from it, issue 27).
        assert at_new.mean() >= 0.5 and at_new.mean() > at_new_before.mean(), (o["name"], at_new.mean(),
                                                                                at_new_before.mean())
        assert at_old_after.mean() <= 0.1 and at_old_after.mean() <= at_old_before.mean(), o["name"]


@pytest.mark.slow
def test_lineage_names_the_parent_and_the_capture(changed_tiny):
    root, sc = changed_tiny["root"], changed_tiny["sc"]
    parent, meta = read_meta(root / "before"), read_meta(root / "after")
    lin = meta["lineage"]
    assert lin["parent"]["bundle_sha256"] == bundle_digest(parent)
    assert lin["parent"]["map_id"] == parent["map_id"] != meta["map_id"]
    assert lin["capture_sha256"] == capture_digest(sc / "update") and len(lin["capture_sha256"]) == 64
    assert lin["updates"] == 1 and lin["history"] == []
    assert datetime.fromisoformat(lin["updated"]).tzinfo is not None
    assert meta["capture"]["poses"] == parent["capture"]["poses"] + len(read_capture(sc / "update"))
    # The replay poses are kept, and not counted as served bytes.
    assert REPLAY_FILE in meta["files"] and meta["parts"][REPLAY_FILE]["role"] == "update"
    assert meta["served_bytes"] == sum(p["bytes"] for f, p in meta["parts"].items() if f != REPLAY_FILE)
    # A second update chains the lineage.
    cap = read_capture(sc / "update")
    _, rep = update_map(root / "after", cap, root / "after2", UpdateConfig(epochs=1, min_steps=1))
    lin2 = read_meta(root / "after2")["lineage"]
    assert lin2["updates"] == 2 and lin2["history"][0]["parent"]["bundle_sha256"] == bundle_digest(parent)
    assert lin2["parent"]["bundle_sha256"] == bundle_digest(meta)


def test_a_build_keeps_the_replay_poses_and_they_reproduce_the_fields_outputs(tiny_site):
    meta = read_meta(tiny_site["bundle"])
    cap = read_capture(tiny_site["capture"])
    rp = load_replay(Path(tiny_site["bundle"]) / REPLAY_FILE)
    np.testing.assert_allclose(rp, replay_poses(cap.poses, cap.steps).astype(np.float64))
    assert 0 < len(rp) < len(cap) and meta["parts"][REPLAY_FILE]["role"] == "update"
    field = load_bundle(tiny_site["bundle"], evaluation=False).field
    mu0, k0 = field.predict(rp)
    P = torch.as_tensor(rp, dtype=torch.float32)
    with torch.no_grad():
        loss = replay_loss(field, P, torch.as_tensor(mu0), torch.log(torch.as_tensor(k0)), torch.ones(len(rp)))
    assert float(loss) < 1e-5  # the targets are the field's own outputs


def test_replay_keeps_what_the_field_knew_away_from_the_new_drive():
    """A field fitted to two regions, then trained on a change in one of them: with replay the other
    region's outputs stay; without it they drift to the new views'."""
    from lamp_core.field import field_preset
    from lamp_core.geometry import camera_quat_from_yaw
    from lamp_core.train import TrainConfig, train_field

    rng = np.random.default_rng(0)
    d = 32
    a, b, c = (v / np.linalg.norm(v) for v in rng.standard_normal((3, d)))

    def poses(x0: float, n: int) -> np.ndarray:
        xy = np.stack([x0 + rng.uniform(0, 10, n), rng.uniform(0, 10, n)], 1)
        return np.concatenate([xy, np.full((n, 1), 1.2), camera_quat_from_yaw(rng.uniform(-np.pi, np.pi, n))], 1)

    pa, pb = poses(0, 400), poses(40, 400)
    z = np.concatenate([np.tile(a, (400, 1)), np.tile(b, (400, 1))]) + 0.05 * rng.standard_normal((800, d))
    base, _ = train_field(np.concatenate([pa, pb]), z, field_preset("tiny", d),
                          TrainConfig(epochs=60, batch_size=128, lr=5e-3, patience=None))
    mu0, k0 = base.predict(pb)
    new_z = np.tile(c, (400, 1)).astype(np.float32)
    cos = {}
    for name, weight in (("replay", 1.0), ("none", 0.0)):
        f, _ = train_field(np.concatenate([pa, pb]), z, field_preset("tiny", d),
                           TrainConfig(epochs=60, batch_size=128, lr=5e-3, patience=None))
        rw = replay_weights(pb[:, :2], pa[:, :2], 8.0, 8.0)
        assert (rw == 1).all()  # region b is 30 m from every new view
        _finetune(f, pa, new_z, pb, mu0, k0, rw, UpdateConfig(batch_size=128, min_steps=200, replay_weight=weight,
                                                              lr=5e-3))
        cos[name] = float((f.predict(pb)[0] * b).sum(1).mean())
        assert float((f.predict(pa)[0] * c).sum(1).mean()) > 0.9  # the change is learnt either way
    assert cos["replay"] > 0.9 and cos["replay"] > cos["none"] + 0.05, cos


def test_replay_targets_near_new_views_are_dropped_then_faded():
    w = replay_weights(np.array([[0.0, 0.0], [9.0, 0.0], [12.0, 0.0], [30.0, 0.0]]), np.array([[0.0, 0.0]]), 8.0, 8.0)
    np.testing.assert_allclose(w, [0.0, 1 / 8, 0.5, 1.0])
    np.testing.assert_allclose(replay_weights(np.array([[5.0, 0], [9.0, 0]]), np.zeros((1, 2)), 8.0, 0.0), [0, 1])


@pytest.mark.parametrize("field, value, code", [
    ("encoder", "open_clip:ViT-B-32:laion2b_s34b_b79k", "UPDATE_ENCODER_MISMATCH"),
    ("embedding_dim", 512, "UPDATE_ENCODER_MISMATCH"),
    ("frame_id", "odom", "UPDATE_FRAME_MISMATCH"),
    ("level", "L2", "UPDATE_LEVEL_MISMATCH"),
    ("site", "elsewhere", "UPDATE_LEVEL_MISMATCH"),
])
def test_updates_that_cannot_apply_are_refused_and_write_nothing(tiny_site, tmp_path, field, value, code):
    cap = replace(read_capture(tiny_site["capture"]), **{field: value})
    with pytest.raises(UpdateError) as e:
        update_map(tiny_site["bundle"], cap, tmp_path / "out")
    assert e.value.code == code and str(value) in str(e.value)
    assert not (tmp_path / "out").exists()


def test_a_drive_far_from_the_map_is_refused(tiny_site, tmp_path):
    cap = read_capture(tiny_site["capture"])
    far = cap.poses.copy()
    far[:, 0] += 500.0
    with pytest.raises(UpdateError) as e:
        update_map(tiny_site["bundle"], replace(cap, poses=far), tmp_path / "out")
    assert e.value.code == "UPDATE_DRIVE_DISJOINT"
    assert not (tmp_path / "out").exists()
