import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lamp_core.errors import CaptureError
from lamp_core.geometry import poses_to_matrices
from lamp_core.importers import align_poses, import_tum, read_alignment_points
from lamp_core.importers.align import fit_alignment
from lamp_core.importers.cli import main as cli_main

S, R, T = 2.5, Rotation.from_euler("xyz", [0.1, -0.3, 1.2]).as_matrix(), np.array([10.0, -4.0, 0.5])


def write_points(path, src, dst, noise=None, extra=True):
    lines = ["# surveyed markers", "name,src_x,src_y,src_z,dst_x,dst_y,dst_z" if extra else
             "src_x,src_y,src_z,dst_x,dst_y,dst_z"]
    for i, (a, b) in enumerate(zip(src, dst)):
        row = [*a, *b]
        lines.append((f"m{i}," if extra else "") + ",".join(repr(float(v)) for v in row))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_recovers_known_similarity_and_moves_poses(tmp_path, poses7):
    src = np.random.default_rng(0).uniform(-3, 3, size=(5, 3))
    dst = S * src @ R.T + T
    pts = write_points(tmp_path / "p.csv", src, dst)
    aligned, res = align_poses(poses7, pts)
    assert res.scale == pytest.approx(S, rel=1e-9)
    np.testing.assert_allclose(res.rotation, R, atol=1e-9)
    np.testing.assert_allclose(res.translation, T, atol=1e-9)
    assert res.rms_residual_m < 1e-9 and res.n_points == 5
    Tm = poses_to_matrices(poses7)
    want_pos = S * Tm[:, :3, 3] @ R.T + T
    np.testing.assert_allclose(aligned[:, :3], want_pos, atol=1e-9)
    np.testing.assert_allclose(poses_to_matrices(aligned)[:, :3, :3], R @ Tm[:, :3, :3], atol=1e-9)


def test_rms_residual_reported(tmp_path):
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    dst = src.copy()
    dst[0, 0] += 0.1  # one bad marker
    res = fit_alignment(src, dst)
    fitted = res.apply_points(src)
    want = np.sqrt(np.mean(np.sum((fitted - dst) ** 2, axis=1)))
    assert res.rms_residual_m == pytest.approx(want, rel=1e-12)
    assert 0.0 < res.rms_residual_m < 0.1


def test_bad_points_files(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("src_x,src_y,src_z,dst_x,dst_y\n1,2,3,4,5\n")
    with pytest.raises(CaptureError, match=r"p.csv, row 0: header lacks column\(s\) \['dst_z'\]"):
        read_alignment_points(f)
    f.write_text("src_x,src_y,src_z,dst_x,dst_y,dst_z\n0,0,0,0,0,0\n1,0,0,1,0,0\n0,1,0,0,oops,0\n")
    with pytest.raises(CaptureError, match=r"row 3, column 'dst_y': not a number: 'oops'"):
        read_alignment_points(f)
    f.write_text("src_x,src_y,src_z,dst_x,dst_y,dst_z\n0,0,0,0,0,0\n1,0,0,1,0,0\n")
    with pytest.raises(CaptureError, match="at least 3 point pairs, got 2"):
        read_alignment_points(f)
    f.write_text("src_x,src_y,src_z,dst_x,dst_y,dst_z\n0,0,0,0,0,0\n1,0,0,1,0,0\n2,0,0,2,0,0\n")
    with pytest.raises(CaptureError, match="collinear"):
        align_poses(np.array([[0, 0, 0, 0, 0, 0, 1.0]]), f)


def test_import_with_align_cli(tmp_path, kit, capsys):
    poses = kit.known_poses(4)
    stamps = 100.0 + np.arange(4)
    (tmp_path / "t.txt").write_text("\n".join(f"{t} " + " ".join(repr(float(v)) for v in p) for t, p in zip(stamps, poses)))
    for i, t in enumerate(stamps):
        kit.write_png(tmp_path / "rgb" / f"{t:.6f}.png", kit.colour(i))
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    write_points(tmp_path / "p.csv", src, S * src @ R.T + T, extra=False)
    rc = cli_main(["tum", str(tmp_path / "t.txt"), "--images", str(tmp_path / "rgb"), "--axes", "opencv",
                   "--out", str(tmp_path / "cap"), "--align", str(tmp_path / "p.csv")])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["alignment"]["scale"] == pytest.approx(S)
    assert out["alignment"]["rms_residual_m"] < 1e-9
    cap = import_tum(tmp_path / "t.txt", tmp_path / "cap2", site="s", level="L1", axes="opencv",
                     images=tmp_path / "rgb", align=tmp_path / "p.csv")
    np.testing.assert_allclose(cap.poses[:, :3], S * poses[:, :3] @ R.T + T, atol=1e-9)
    assert cap.meta["alignment"]["n_points"] == 4
