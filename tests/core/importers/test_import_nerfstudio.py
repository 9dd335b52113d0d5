import json

import numpy as np
import pytest
from PIL import Image

from lamp_core.capture import read_capture
from lamp_core.errors import CaptureError
from lamp_core.geometry import poses_to_matrices
from lamp_core.importers import import_nerfstudio
from lamp_core.importers.cli import main as cli_main

OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def write_ns(root, poses, kit, *, applied=None, names=None):
    """Write transforms.json with OpenGL camera axes for known OpenCV poses."""
    T = poses_to_matrices(poses) @ OPENGL  # OpenCV -> OpenGL axes (the same diag flips back)
    frames = []
    for i in range(len(poses)):
        name = names[i] if names else f"images/frame_{i + 1:05d}.png"
        kit.write_png(root / name, kit.colour(i))
        Ti = T[i] if applied is None else applied @ T[i]
        frames.append({"file_path": name, "transform_matrix": Ti.tolist()})
    data = {"camera_model": "OPENCV", "fl_x": 500, "fl_y": 500, "cx": 8, "cy": 6, "w": 16, "h": 12,
            "frames": frames[::-1]}  # reversed: the importer orders by name
    if applied is not None:
        data["applied_transform"] = applied[:3].tolist()
    (root / "transforms.json").write_text(json.dumps(data))
    return root / "transforms.json"


def test_roundtrip_opengl_to_opencv(tmp_path, poses7, kit):
    src = tmp_path / "ns"
    write_ns(src, poses7, kit)
    cap = import_nerfstudio(src / "transforms.json", tmp_path / "cap", site="s", level="L2")
    kit.assert_same_poses(cap.poses, poses7)
    assert cap.site == "s" and cap.level == "L2" and len(cap) == len(poses7)
    assert cap.images == [f"images/frame_{i + 1:05d}.png" for i in range(len(poses7))]
    assert list(cap.steps) == list(range(len(poses7)))
    # images were copied, with their pixels
    for i, rel in enumerate(cap.images):
        assert Image.open(cap.root / rel).getpixel((0, 0)) == kit.colour(i)
    again = read_capture(tmp_path / "cap")
    kit.assert_same_poses(again.poses, poses7)


def test_optical_axis_convention(tmp_path, kit):
    # An OpenGL camera looking along world +x (its -z axis = +x, y up = +z) must become an
    # OpenCV camera whose +z is +x and whose +y (down) is -z.
    R_gl = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    T = np.eye(4)
    T[:3, :3] = R_gl
    T[:3, 3] = [1, 2, 3]
    src = tmp_path / "ns"
    kit.write_png(src / "a.png", (1, 2, 3))
    (src / "transforms.json").write_text(json.dumps({"frames": [{"file_path": "a.png",
                                                                 "transform_matrix": T.tolist()}]}))
    cap = import_nerfstudio(src, tmp_path / "cap", site="s", level="L1")
    R = poses_to_matrices(cap.poses)[0, :3, :3]
    np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(cap.poses[0, :3], [1, 2, 3])


def test_applied_transform_kept_or_undone(tmp_path, poses7, kit):
    A = np.array([[0.0, 1.0, 0.0, 0.5], [1.0, 0.0, 0.0, -1.0], [0.0, 0.0, -1.0, 2.0], [0, 0, 0, 1.0]])
    src = tmp_path / "ns"
    write_ns(src, poses7, kit, applied=A)
    kept = import_nerfstudio(src, tmp_path / "kept", site="s", level="L1")
    want_kept = A @ poses_to_matrices(poses7)
    np.testing.assert_allclose(poses_to_matrices(kept.poses), want_kept, atol=1e-6)
    assert kept.meta["import"]["applied_transform"] == A[:3].tolist()
    undone = import_nerfstudio(src, tmp_path / "undone", site="s", level="L1", undo_applied_transform=True)
    kit.assert_same_poses(undone.poses, poses7)
    assert undone.meta["import"]["applied_transform_undone"] is True


def test_bad_files_name_file_row_column(tmp_path, poses7, kit):
    src = tmp_path / "ns"
    f = write_ns(src, poses7[:3], kit)
    good = json.loads(f.read_text())

    f.write_text(f.read_text()[:-40])  # truncated
    with pytest.raises(CaptureError, match="transforms.json.*invalid JSON"):
        import_nerfstudio(src, tmp_path / "o1", site="s", level="L1")

    bad = json.loads(json.dumps(good))
    bad["frames"][1]["transform_matrix"] = [[1, 0, 0], [0, 1, 0]]
    f.write_text(json.dumps(bad))
    with pytest.raises(CaptureError, match=r"row 1, column 'transform_matrix'.*shape"):
        import_nerfstudio(src, tmp_path / "o2", site="s", level="L1")

    bad = json.loads(json.dumps(good))
    m = np.array(bad["frames"][0]["transform_matrix"])
    m[:3, :3] *= 2.0  # not rigid
    bad["frames"][0]["transform_matrix"] = m.tolist()
    f.write_text(json.dumps(bad))
    with pytest.raises(CaptureError, match=r"row 0, column 'transform_matrix'.*not a rotation"):
        import_nerfstudio(src, tmp_path / "o3", site="s", level="L1")

    bad = json.loads(json.dumps(good))
    bad["frames"][2]["file_path"] = "images/nope.png"
    f.write_text(json.dumps(bad))
    with pytest.raises(CaptureError, match=r"row 2, column 'file_path'.*nope.png.*not found"):
        import_nerfstudio(src, tmp_path / "o4", site="s", level="L1")

    bad = json.loads(json.dumps(good))
    del bad["frames"][0]["transform_matrix"]
    f.write_text(json.dumps(bad))
    with pytest.raises(CaptureError, match=r"missing 'transform_matrix'"):
        import_nerfstudio(src, tmp_path / "o5", site="s", level="L1")
    assert not (tmp_path / "o5").exists()


def test_refuses_to_overwrite_or_replace_source(tmp_path, poses7, kit):
    src = tmp_path / "ns"
    write_ns(src, poses7[:2], kit)
    with pytest.raises(CaptureError, match="would replace the input"):
        import_nerfstudio(src, src, site="s", level="L1")
    import_nerfstudio(src, tmp_path / "cap", site="s", level="L1")
    with pytest.raises(CaptureError, match="already exists.*--overwrite"):
        import_nerfstudio(src, tmp_path / "cap", site="s", level="L1")
    cap = import_nerfstudio(src, tmp_path / "cap", site="s2", level="L1", overwrite=True)
    assert cap.site == "s2"


def test_cli_standalone(tmp_path, poses7, kit, capsys):
    src = tmp_path / "ns"
    write_ns(src, poses7, kit)
    rc = cli_main(["nerfstudio", str(src), "--out", str(tmp_path / "cap"), "--site", "campus",
                   "--level", "B1", "--encoder", "open_clip:ViT-B-32:laion2b_s34b_b79k"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_poses"] == len(poses7) and out["level"] == "B1"
    cap = read_capture(tmp_path / "cap")
    assert cap.encoder == "open_clip:ViT-B-32:laion2b_s34b_b79k"
    kit.assert_same_poses(cap.poses, poses7)
    # a bad input is reported, not raised, by the CLI
    rc = cli_main(["import", "nerfstudio", str(tmp_path / "missing"), "--out", str(tmp_path / "x")])
    assert rc == 2
    assert "transforms.json not found" in capsys.readouterr().err


def test_cli_embed_and_lamp_entry_point(tmp_path, poses7, kit, capsys, monkeypatch):
    pytest.importorskip("open_clip")
    from lamp_core.cli import main as lamp_main

    monkeypatch.setenv("LAMP_ALLOW_RANDOM_WEIGHTS", "1")
    src = tmp_path / "ns"
    write_ns(src, poses7, kit)
    rc = lamp_main(["import", "nerfstudio", str(src), "--out", str(tmp_path / "cap"), "--encoder",
                    "open_clip:lamp-tiny:random", "--embed", "--device", "cpu", "--batch-size", "3"])
    assert rc == 0
    assert json.loads(capsys.readouterr().out)["embedded"] is True
    cap = read_capture(tmp_path / "cap")
    assert cap.embeddings.shape == (len(poses7), 32) and cap.embedding_dim == 32
    np.testing.assert_allclose(np.linalg.norm(cap.embeddings, axis=1), 1.0, atol=1e-5)
