import json

import numpy as np
import pytest

from lamp_core.capture import Capture, read_capture, write_capture
from lamp_core.errors import CaptureError
from lamp_core.geometry import camera_quat_from_yaw


def make_capture(n=5, d=8):
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(n, 3))
    q = camera_quat_from_yaw(rng.uniform(-3, 3, n))
    emb = rng.normal(size=(n, d)).astype(np.float32)
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    return Capture(site="s", level="L1", encoder="test:enc", poses=np.concatenate([pos, q], 1),
                   ids=[f"p{i}" for i in range(n)], embeddings=emb,
                   trajectory_step=np.arange(n) // 2, embedding_dim=d)


def test_roundtrip(tmp_path):
    cap = make_capture()
    write_capture(cap, tmp_path / "cap")
    back = read_capture(tmp_path / "cap")
    np.testing.assert_allclose(back.poses, cap.poses, atol=1e-12)
    np.testing.assert_allclose(back.embeddings, cap.embeddings, atol=1e-6)
    assert back.ids == cap.ids and back.site == "s" and back.level == "L1"
    np.testing.assert_array_equal(back.trajectory_step, cap.trajectory_step)


def _write(tmp_path, rows, header="id,tx,ty,tz,qx,qy,qz,qw", emb=None, meta=None):
    d = tmp_path / "c"
    d.mkdir(exist_ok=True)
    (d / "capture.json").write_text(json.dumps(meta or {"format": "lamp-capture/1", "site": "s", "level": "L1",
                                                        "encoder": "e", "embedding_dim": 4}))
    (d / "poses.csv").write_text(header + "\n" + "\n".join(rows) + "\n")
    if emb is None:
        emb = np.eye(4, dtype=np.float32)[: len(rows)]
    np.save(d / "embeddings.npy", emb)
    return d


GOOD = "a,0,0,0,0,0,0,1"


@pytest.mark.parametrize("row,col,msg", [
    ("b,nan,0,0,0,0,0,1", "tx", "non-finite"),
    ("b,0,0,0,0,0,0,0", "qw", "zero quaternion"),
    ("b,0,0,0,0,0,0,2", "qw", "norm"),
    ("b,0,x,0,0,0,0,1", "ty", "not a number"),
])
def test_bad_rows_name_file_row_column(tmp_path, row, col, msg):
    d = _write(tmp_path, [GOOD, row])
    with pytest.raises(CaptureError) as e:
        read_capture(d)
    s = str(e.value)
    assert "poses.csv" in s and "row 2" in s and f"column '{col}'" in s and msg in s


def test_near_unit_quaternion_is_normalised(tmp_path):
    d = _write(tmp_path, [GOOD, "b,0,0,0,0,0,0,1.0005"])
    cap = read_capture(d)
    np.testing.assert_allclose(np.linalg.norm(cap.poses[:, 3:], axis=1), 1.0)


def test_row_count_mismatch(tmp_path):
    d = _write(tmp_path, [GOOD, "b,0,0,0,0,0,0,1"], emb=np.eye(4, dtype=np.float32)[:3])
    with pytest.raises(CaptureError, match=r"embeddings.npy.*3 rows but poses.csv has 2"):
        read_capture(d)


def test_dimension_mismatch(tmp_path):
    d = _write(tmp_path, [GOOD], emb=np.ones((1, 5), np.float32))
    with pytest.raises(CaptureError, match="dimension 5"):
        read_capture(d)


def test_nan_embedding(tmp_path):
    e = np.eye(4, dtype=np.float32)[:2]
    e[1, 2] = np.nan
    d = _write(tmp_path, [GOOD, "b,0,0,0,0,0,0,1"], emb=e)
    with pytest.raises(CaptureError, match=r"row 2, column '2'"):
        read_capture(d)


def test_missing_image(tmp_path):
    d = _write(tmp_path, ["a,0,0,0,0,0,0,1,images/a.png"], header="id,tx,ty,tz,qx,qy,qz,qw,image")
    with pytest.raises(CaptureError, match=r"row 1, column 'image'.*not found"):
        read_capture(d)


def test_missing_files_and_bad_header(tmp_path):
    with pytest.raises(CaptureError, match="does not exist"):
        read_capture(tmp_path / "nope")
    d = _write(tmp_path, ["a,0,0,0,0,0,1"], header="id,tx,ty,tz,qx,qy,qw")
    with pytest.raises(CaptureError, match="lacks column"):
        read_capture(d)
    d = _write(tmp_path, [GOOD, "b,0,0,0,0,0,1"])
    with pytest.raises(CaptureError, match="row 2: 7 fields"):
        read_capture(d)
    d = _write(tmp_path, [GOOD, GOOD])
    with pytest.raises(CaptureError, match="duplicate id"):
        read_capture(d)


def test_wrong_format(tmp_path):
    d = _write(tmp_path, [GOOD], meta={"format": "other", "site": "s", "level": "L1", "encoder": "e"})
    with pytest.raises(CaptureError, match="format"):
        read_capture(d)
