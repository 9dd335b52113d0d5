"""The whole pipeline on the tiny simulated site: simulate, build, query, evaluate, CLI."""

import json
import subprocess
import sys

import numpy as np

from lamp_core.bundle import load_bundle
from lamp_core.encoders import get_encoder
from lamp_core.evaluate import EvalConfig, evaluate
from lamp_core.geometry import camera_quat_from_yaw


def test_build_report(tiny_site):
    rep = tiny_site["report"]
    assert rep["graph"]["nodes"] == 120 and rep["graph"]["full_connected"]
    # The field explains held-out views far better than their mean direction would.
    assert rep["training"]["val_mean_cos"] > 0.9


def test_large_objects_found_within_success_radius(tiny_site):
    m = load_bundle(tiny_site["bundle"])
    truth = tiny_site["truth"]
    R = truth["success_radius_m"]
    enc = get_encoder(m.encoder_id)
    s = np.asarray(truth["starts"][0], float)
    start = np.concatenate([s[:3], camera_quat_from_yaw(s[3])])
    node_xy = m.graph.poses[:, :2]
    hits, chance, n = 0, 0.0, 0
    for obj in truth["objects"]:
        if obj["size_class"] != "large":
            continue
        c = np.asarray(obj["center"][:2])
        for text in [obj["sensor_description"], *obj["queries"]]:
            res = m.query(enc.embed_text([text])[0], start)
            hits += np.linalg.norm(res.goal_pose[:2] - c) <= R
            n += 1
        # A goal drawn at a random node would succeed this often.
        chance += np.mean(np.linalg.norm(node_xy - c, axis=1) <= R)
    chance /= sum(o["size_class"] == "large" for o in truth["objects"])
    rate = hits / n
    assert rate >= 0.5, f"large-object success {rate:.2f} (chance {chance:.2f})"
    assert rate >= 3 * chance


def test_evaluate_reports_all_methods(tiny_site):
    m = load_bundle(tiny_site["bundle"])
    rep = evaluate(m, tiny_site["truth"], EvalConfig(queries_per_object=1, starts=1, ablations=True))
    assert set(rep["methods"]) == {"implicit", "implicit_coarse_only", "explicit", "implicit_paper_coarse"}
    for method in rep["methods"].values():
        for sub in ("all", "easy", "hard"):
            s = method[sub]
            assert s["n"] > 0 and 0.0 <= s["success_rate"] <= 1.0 and 0.0 <= s["spl"] <= s["success_rate"]
    assert rep["memory"]["implicit_bytes"] > 0
    assert rep["memory"]["dense_explicit_bytes"] > rep["memory"]["explicit_bytes"]


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "lamp_core.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_cli_query_and_batch(tiny_site, tmp_path):
    out = run_cli("query", str(tiny_site["bundle"]), "--text", "a bus stop", "--start", "1,2,1.2,0.5",
                  "--compact")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["goal"]["level_name"] == "L1" and set(res["goal"]["pose"]["orientation"]) == set("xyzw")
    assert res["coarse_path"]["node_ids"] and res["fine_path"]["poses"]
    assert set(res["timing_ms"]) >= {"text_embed", "coarse", "fine", "total"}
    batch = tmp_path / "goals.jsonl"
    batch.write_text('{"text": "a tree", "start": [0, 0, 1.2, 0]}\n{"text": ""}\nnot json\n')
    out = run_cli("query", str(tiny_site["bundle"]), "--batch", str(batch))
    lines = [json.loads(x) for x in out.stdout.splitlines()]
    assert len(lines) == 3 and "goal" in lines[0]
    assert lines[1]["error"]["code"] == "EMPTY_TEXT" and lines[2]["error"]["code"] == "BAD_REQUEST"


def test_cli_errors_are_clean(tiny_site, tmp_path):
    out = run_cli("query", str(tiny_site["bundle"]), "--text", "x", "--start", "1,nan,2")
    assert out.returncode == 2 and "BAD_POSE" in out.stderr and "Traceback" not in out.stderr
    out = run_cli("build", str(tmp_path / "missing"), "--out", str(tmp_path / "b"))
    assert out.returncode == 2 and "does not exist" in out.stderr


def test_cli_eval_json(tiny_site):
    out = run_cli("eval", str(tiny_site["bundle"]), "--truth", str(tiny_site["capture"] / "truth.json"),
                  "--json", "--queries-per-object", "1", "--starts", "1")
    assert out.returncode == 0, out.stderr
    assert "implicit" in json.loads(out.stdout)["methods"]


def test_rig_heading_offsets():
    from lamp_core.build import rig_heading_offsets
    from lamp_core.capture import Capture

    yaws = np.array([0.3, 0.3 + np.pi / 2, 0.3 + np.pi, 0.3 - np.pi / 2] * 3)
    poses = np.concatenate([np.zeros((12, 3)), camera_quat_from_yaw(yaws)], 1)
    cap = Capture(site="s", level="L1", encoder="e", poses=poses, ids=[str(i) for i in range(12)],
                  trajectory_step=np.repeat(np.arange(3), 4))
    np.testing.assert_allclose(rig_heading_offsets(cap), [0, np.pi / 2, np.pi, 3 * np.pi / 2], atol=1e-9)
    one = Capture(site="s", level="L1", encoder="e", poses=poses[:3], ids=["a", "b", "c"])
    assert rig_heading_offsets(one) == [0.0]


def test_bundle_records_rig(tiny_site):
    m = load_bundle(tiny_site["bundle"])
    np.testing.assert_allclose(m.rig_offsets, [0, np.pi / 2, np.pi, 3 * np.pi / 2], atol=1e-6)
