"""The embedding stage: cached per capture and encoder, resumable, nothing encoded twice."""

import json
import os

import numpy as np
import pytest
from PIL import Image

from lamp_core.capture import Capture, read_capture, write_capture
from lamp_core.embed import default_cache_dir, ensure_embeddings, sanitize_encoder_id
from lamp_core.errors import CaptureError, EncoderError
from lamp_core.geometry import camera_quat_from_yaw

N = 10


class CountingEncoder:
    """Embeds an image by its mean colour (so the row of each image is known) and counts
    calls; raises after ``fail_after`` batches to simulate an interruption."""

    id = "test:counting-encoder"
    dim = 8

    def __init__(self, fail_after=None):
        self.calls, self.seen, self.fail_after = 0, [], fail_after

    def embed_text(self, texts):
        raise NotImplementedError

    def embed_images(self, images):
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise RuntimeError("simulated crash")
        self.calls += 1
        out = []
        for im in images:
            r, g, b = np.asarray(im, dtype=np.float64).reshape(-1, 3).mean(0)
            self.seen.append(int(round(r)))
            out.append([1.0, r / 255, g / 255, b / 255, np.sin(r), np.cos(g), r * g / 65025, 0.5])
        out = np.asarray(out, dtype=np.float32)
        return out / np.linalg.norm(out, axis=1, keepdims=True)


def make_capture(root, n=N, with_images=True):
    stage = root.parent / f"{root.name}-stage"
    rels = []
    for i in range(n):
        rel = f"images/{i:03d}.png"
        (stage / "images").mkdir(parents=True, exist_ok=True)
        Image.new("RGB", (8, 6), (10 * i + 5, 100, 50 + i)).save(stage / rel)
        rels.append(rel)
    poses = np.concatenate([np.stack([np.arange(n), np.zeros(n), np.ones(n)], 1),
                            camera_quat_from_yaw(np.zeros(n))], 1)
    cap = Capture(site="s", level="L1", encoder=CountingEncoder.id, poses=poses, ids=[str(i) for i in range(n)],
                  images=rels if with_images else None,
                  embeddings=None if with_images else np.eye(n, 8, dtype=np.float32) + 0.1,
                  root=stage)
    write_capture(cap, root)
    return read_capture(root)


def test_interrupted_run_resumes_without_reencoding(tmp_path):
    cap = make_capture(tmp_path / "cap")
    reference = ensure_embeddings(make_capture(tmp_path / "ref"), CountingEncoder(), batch_size=3, progress=False)

    crashing = CountingEncoder(fail_after=2)
    with pytest.raises(RuntimeError, match="simulated crash"):
        ensure_embeddings(cap, crashing, batch_size=3, progress=False)
    assert crashing.calls == 2 and len(crashing.seen) == 6
    cdir = default_cache_dir(cap, CountingEncoder.id)
    assert len(list(cdir.glob("chunk_*.npy"))) == 2
    man = json.loads((cdir / "manifest.json").read_text())
    assert man["done_chunks"] == 2 and man["total_chunks"] == 4 and man["encoder"] == CountingEncoder.id

    resumed = CountingEncoder()
    emb = ensure_embeddings(cap, resumed, batch_size=3, progress=False)
    assert sorted(resumed.seen) == sorted(set(range(5, 10 * N + 5, 10)) - set(crashing.seen))
    assert not set(resumed.seen) & set(crashing.seen)  # no image encoded twice
    np.testing.assert_array_equal(emb, reference)
    assert emb.shape == (N, 8) and emb.dtype == np.float32

    again = CountingEncoder()
    np.testing.assert_array_equal(ensure_embeddings(cap, again, batch_size=3, progress=False), reference)
    assert again.calls == 0


def test_cache_layout_survives_other_batch_size_and_detects_changed_images(tmp_path):
    cap = make_capture(tmp_path / "cap")
    first = ensure_embeddings(cap, CountingEncoder(), batch_size=4, progress=False)
    other = CountingEncoder()
    np.testing.assert_array_equal(ensure_embeddings(cap, other, batch_size=2, progress=False), first)
    assert other.calls == 0  # the cache keeps its chunk layout (4 rows)

    img = cap.root / cap.images[5]
    Image.new("RGB", (8, 6), (250, 1, 1)).save(img)
    st = img.stat()
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    changed = CountingEncoder()
    emb = ensure_embeddings(cap, changed, batch_size=4, progress=False)
    assert sorted(changed.seen) == [45, 65, 75, 250]  # only the chunk holding row 5 (rows 4..7)
    np.testing.assert_array_equal(emb[:4], first[:4])
    assert np.abs(emb[5] - first[5]).max() > 1e-3
    assert len(list(default_cache_dir(cap, CountingEncoder.id).glob("chunk_*.npy"))) == 3  # stale chunk removed


def test_write_to_capture_and_reuse(tmp_path):
    cap = make_capture(tmp_path / "cap")
    enc = CountingEncoder()
    emb = ensure_embeddings(cap, enc, batch_size=5, progress=False, write_to_capture=True)
    back = read_capture(tmp_path / "cap")
    np.testing.assert_allclose(back.embeddings, emb, atol=1e-6)
    assert back.encoder == enc.id and back.embedding_dim == 8
    fresh = CountingEncoder()
    np.testing.assert_allclose(ensure_embeddings(back, fresh, progress=False), emb, atol=1e-6)
    assert fresh.calls == 0  # the capture's own embeddings from the same encoder


def test_errors(tmp_path):
    no_images = make_capture(tmp_path / "noimg", with_images=False)
    other = CountingEncoder()
    other.id = "test:another"
    with pytest.raises(CaptureError, match="no images to embed"):
        ensure_embeddings(no_images, other, progress=False)

    cap = make_capture(tmp_path / "cap", n=4)
    (cap.root / cap.images[2]).write_bytes(b"not a png")
    with pytest.raises(CaptureError, match=r"poses.csv, row 3, column 'image': cannot decode image"):
        ensure_embeddings(cap, CountingEncoder(), batch_size=2, progress=False)
    assert len(list(default_cache_dir(cap, CountingEncoder.id).glob("chunk_*.npy"))) == 1  # first chunk kept

    class Wrong(CountingEncoder):
        def embed_images(self, images):
            return np.ones((len(images), 3), np.float32)

    cap2 = make_capture(tmp_path / "cap2", n=2)
    with pytest.raises(EncoderError, match=r"returned shape \(2, 3\).*expected \(2, 8\)"):
        ensure_embeddings(cap2, Wrong(), progress=False)
    with pytest.raises(EncoderError, match="batch_size"):
        ensure_embeddings(cap2, CountingEncoder(), batch_size=0)


def test_sanitised_cache_dir_names():
    assert sanitize_encoder_id("open_clip:ViT-B-32:laion2b_s34b_b79k") == "open_clip__ViT-B-32__laion2b_s34b_b79k"
    assert "/" not in sanitize_encoder_id("a/b:../c")


def test_with_a_real_open_clip_model(tmp_path, monkeypatch):
    pytest.importorskip("open_clip")
    from lamp_core.clip import OpenClipEncoder

    monkeypatch.setenv("LAMP_ALLOW_RANDOM_WEIGHTS", "1")
    cap = make_capture(tmp_path / "cap", n=5)
    enc = OpenClipEncoder.from_id("open_clip:lamp-tiny:random")
    emb = ensure_embeddings(cap, enc, batch_size=2, progress=False)
    assert emb.shape == (5, 32)
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    assert (tmp_path / "cap" / ".lamp-cache" / "open_clip__lamp-tiny__random" / "manifest.json").is_file()
