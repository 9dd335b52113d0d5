import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lamp_core.errors import CaptureError
from lamp_core.importers import import_colmap, read_colmap_model


def cam_from_world(poses):
    """T_world_camera [N,7] -> (qvec wxyz [N,4], tvec [N,3]) of COLMAP's world->camera."""
    R_wc = Rotation.from_quat(poses[:, 3:]).as_matrix()
    R_cw = np.transpose(R_wc, (0, 2, 1))
    t_cw = -np.einsum("nij,nj->ni", R_cw, poses[:, :3])
    q = Rotation.from_matrix(R_cw).as_quat()  # xyzw
    return np.concatenate([q[:, 3:], q[:, :3]], axis=1), t_cw


def names(n):
    return [f"frame_{i:03d}.png" for i in range(n)]


def write_text_model(d, poses, *, points3d=True, flip_sign=False):
    d.mkdir(parents=True, exist_ok=True)
    q, t = cam_from_world(poses)
    if flip_sign:
        q = -q  # q and -q: the same rotation
    (d / "cameras.txt").write_text("# Camera list\n1 PINHOLE 16 12 500 500 8 6\n")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"]
    for i, (qq, tt, nm) in enumerate(zip(q, t, names(len(poses)))):
        lines.append(f"{i + 1} {' '.join(repr(float(x)) for x in qq)} {' '.join(repr(float(x)) for x in tt)} 1 {nm}")
        lines.append("1.0 2.0 -1" if i == 0 else "")
    (d / "images.txt").write_text("\n".join(lines) + "\n")
    if points3d:
        (d / "points3D.txt").write_text("# 3D point list\n")
    return d


def write_binary_model_struct(d, poses):
    """COLMAP's documented binary layout, packed by hand (legacy: no rigs/frames files)."""
    d.mkdir(parents=True, exist_ok=True)
    q, t = cam_from_world(poses)
    cams = struct.pack("<Q", 1) + struct.pack("<IiQQ", 1, 1, 16, 12) + struct.pack("<4d", 500, 500, 8, 6)
    (d / "cameras.bin").write_bytes(cams)
    buf = struct.pack("<Q", len(poses))
    for i, (qq, tt, nm) in enumerate(zip(q, t, names(len(poses)))):
        buf += struct.pack("<I", i + 1) + struct.pack("<4d", *qq) + struct.pack("<3d", *tt)
        buf += struct.pack("<I", 1) + nm.encode() + b"\0"
        pts = [(1.0, 2.0, 2 ** 64 - 1)] if i == 1 else []
        buf += struct.pack("<Q", len(pts)) + b"".join(struct.pack("<ddQ", *p) for p in pts)
    (d / "images.bin").write_bytes(buf)
    (d / "points3D.bin").write_bytes(struct.pack("<Q", 0))
    return d


def write_binary_model_pycolmap(d, poses):
    import pycolmap

    d.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(1, "PINHOLE", 500.0, 16, 12))
    q, t = cam_from_world(poses)
    for i, (qq, tt, nm) in enumerate(zip(q, t, names(len(poses)))):
        rig = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([qq[1], qq[2], qq[3], qq[0]])), tt)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=nm, camera_id=1, image_id=i + 1), rig)
    rec.write_binary(str(d))
    return d


def write_images(root, n, kit):
    for i, nm in enumerate(names(n)):
        kit.write_png(root / "images" / nm, kit.colour(i))


@pytest.mark.parametrize("kind", ["text", "text_no_points", "binary_struct", "binary_pycolmap"])
def test_roundtrip(tmp_path, poses7, kit, kind):
    proj = tmp_path / "proj"
    model = proj / "sparse" / "0"
    if kind == "text":
        write_text_model(model, poses7, flip_sign=True)
    elif kind == "text_no_points":
        write_text_model(model, poses7, points3d=False)
    elif kind == "binary_struct":
        write_binary_model_struct(model, poses7)
    else:
        write_binary_model_pycolmap(model, poses7)
    write_images(proj, len(poses7), kit)
    cap = import_colmap(model, tmp_path / "cap", site="s", level="L1")
    kit.assert_same_poses(cap.poses, poses7)
    assert cap.images == [f"images/{nm}" for nm in names(len(poses7))]
    assert cap.ids == [str(i + 1) for i in range(len(poses7))]
    info = cap.meta["import"]
    assert info["format"] == ("colmap-binary" if kind.startswith("binary") else "colmap-text")
    assert info["reader"] == ("lamp" if kind == "text_no_points" else "pycolmap")


def test_camera_centre_convention(tmp_path, kit):
    # Identity rotation, t_cw = (1, 2, 3): the camera sits at -t = (-1, -2, -3).
    m = tmp_path / "m"
    m.mkdir()
    (m / "cameras.txt").write_text("1 PINHOLE 16 12 500 500 8 6\n")
    (m / "images.txt").write_text("1 1 0 0 0 1 2 3 1 a.png\n\n")
    (m / "points3D.txt").write_text("")
    kit.write_png(tmp_path / "imgs" / "a.png", (9, 9, 9))
    cap = import_colmap(m, tmp_path / "cap", site="s", level="L1", image_dir=tmp_path / "imgs")
    np.testing.assert_allclose(cap.poses[0], [-1, -2, -3, 0, 0, 0, 1], atol=1e-12)


def test_truncated_binary(tmp_path, poses7):
    model = write_binary_model_struct(tmp_path / "m", poses7)
    data = (model / "images.bin").read_bytes()
    (model / "images.bin").write_bytes(data[:-30])
    with pytest.raises(CaptureError, match=r"images.bin, row 6.*truncated"):
        read_colmap_model(model)
    (model / "images.bin").write_bytes(data + b"\0\0\0")
    with pytest.raises(CaptureError, match="3 unexpected bytes"):
        read_colmap_model(model)


def test_bad_text_rows(tmp_path, poses7, kit):
    model = write_text_model(tmp_path / "m", poses7[:3])
    text = (model / "images.txt").read_text().splitlines()
    bad = list(text)
    f = bad[4].split()
    f[3] = "abc"
    bad[4] = " ".join(f)
    (model / "images.txt").write_text("\n".join(bad) + "\n")
    with pytest.raises(CaptureError, match=r"images.txt, row 5, column 'QY': not a number: 'abc'"):
        read_colmap_model(model)
    bad = list(text)
    bad[6] = " ".join(bad[6].split()[:6])  # truncated pose line
    (model / "images.txt").write_text("\n".join(bad) + "\n")
    with pytest.raises(CaptureError, match=r"row 7, column 'TY'.*6 fields"):
        read_colmap_model(model)


def test_missing_image(tmp_path, poses7, kit):
    proj = tmp_path / "proj"
    write_text_model(proj / "sparse" / "0", poses7[:3])
    write_images(proj, 3, kit)
    (proj / "images" / names(3)[1]).unlink()
    with pytest.raises(CaptureError, match=r"images.txt, row 5, column 'NAME'.*frame_001.png.*not found"):
        import_colmap(proj / "sparse" / "0", tmp_path / "cap", site="s", level="L1")


def test_not_a_model(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(CaptureError, match="not a COLMAP model"):
        read_colmap_model(tmp_path / "empty")
