"""open_clip encoder: weight resolution (offline, safe), the encoder contract, devices.

Only random-weight models are built (``lamp-tiny`` and, once, ViT-B-32); nothing is
downloaded: a socket guard makes any network attempt fail the test.
"""

import socket
import time

import numpy as np
import pytest
import torch
from PIL import Image

from lamp_core.errors import EncoderError

open_clip = pytest.importorskip("open_clip")

from lamp_core import clip  # noqa: E402
from lamp_core.clip import OpenClipEncoder, parse_clip_id  # noqa: E402

TINY = "open_clip:lamp-tiny:random"


class Opaque:
    """A class torch.load(weights_only=True) must refuse to unpickle."""

    def __init__(self):
        self.x = 1


@pytest.fixture(autouse=True)
def no_network(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.delenv(clip.ENV_CHECKPOINT, raising=False)
    monkeypatch.delenv(clip.ENV_ALLOW_DOWNLOAD, raising=False)


@pytest.fixture
def allow_random(monkeypatch):
    monkeypatch.setenv(clip.ENV_ALLOW_RANDOM, "1")


@pytest.fixture
def tiny(allow_random):
    return OpenClipEncoder.from_id(TINY, batch_size=3)


def images(n, size=(40, 30)):
    out = []
    for i in range(n):
        a = np.zeros((size[1], size[0], 3), np.uint8)
        a[..., i % 3] = 255
        a[: size[1] // 2, :, (i + 1) % 3] = 40 * i % 256
        out.append(Image.fromarray(a))
    return out


def test_parse_id():
    assert parse_clip_id("open_clip:ViT-B-32:laion2b_s34b_b79k") == ("ViT-B-32", "laion2b_s34b_b79k")
    for bad in ("open_clip:ViT-B-32", "clip:ViT-B-32:x", "open_clip::x"):
        with pytest.raises(EncoderError, match="open_clip:<model>:<pretrained>"):
            parse_clip_id(bad)


def test_random_weights_need_opt_in(monkeypatch):
    monkeypatch.delenv(clip.ENV_ALLOW_RANDOM, raising=False)
    with pytest.raises(EncoderError, match="LAMP_ALLOW_RANDOM_WEIGHTS=1"):
        OpenClipEncoder.from_id(TINY)


def test_missing_checkpoint_fails_fast_and_says_how(monkeypatch, tmp_path):
    missing = tmp_path / "nowhere" / "open_clip_model.safetensors"
    monkeypatch.setenv(clip.ENV_CHECKPOINT, str(missing))
    t = time.perf_counter()
    with pytest.raises(EncoderError) as e:
        OpenClipEncoder.from_id("open_clip:ViT-B-32:laion2b_s34b_b79k")
    assert time.perf_counter() - t < 5.0
    msg = str(e.value)
    assert str(missing) in msg and "$LAMP_CLIP_CHECKPOINT" in msg
    assert "LAMP_CLIP_CHECKPOINT=/path/to/open_clip_model.safetensors" in msg and "--clip-checkpoint" in msg
    with pytest.raises(EncoderError, match=r"from --clip-checkpoint\) does not exist"):
        OpenClipEncoder.from_id("open_clip:ViT-B-32:laion2b_s34b_b79k", checkpoint=missing)


def test_no_weights_offline_fails_fast(tmp_path):
    t = time.perf_counter()
    with pytest.raises(EncoderError) as e:
        OpenClipEncoder.from_id("open_clip:ViT-B-32:laion2b_s34b_b79k", cache_dir=str(tmp_path))
    assert time.perf_counter() - t < 5.0
    msg = str(e.value)
    assert "laion/CLIP-ViT-B-32-laion2B-s34B-b79K" in msg  # which source was looked for
    assert str(tmp_path) in msg
    assert "LAMP_CLIP_CHECKPOINT=" in msg and "LAMP_CLIP_ALLOW_DOWNLOAD=1" in msg
    with pytest.raises(EncoderError, match="not a known open_clip pretrained tag"):
        OpenClipEncoder.from_id("open_clip:ViT-B-32:no_such_tag")


def test_cached_hub_file_is_found_offline(tmp_path):
    snap = tmp_path / "models--org--repo" / "snapshots" / "abc123"
    snap.mkdir(parents=True)
    (snap / "open_clip_model.safetensors").write_bytes(b"x")
    (tmp_path / "models--org--repo" / "refs").mkdir()
    (tmp_path / "models--org--repo" / "refs" / "main").write_text("abc123")
    found, looked = clip._cached_tag_file({"hf_hub": "org/repo/"}, str(tmp_path))
    assert found is not None and found.name == "open_clip_model.safetensors"
    assert found.resolve() == (snap / "open_clip_model.safetensors").resolve()
    none, looked = clip._cached_tag_file({"hf_hub": "org/other/"}, str(tmp_path))
    assert none is None and any("org/other/open_clip_model.safetensors" in x for x in looked)


def test_tiny_encoder_contract(tiny):
    assert tiny.id == TINY and tiny.dim == 32 and tiny.random_weights is True
    assert tiny.device == "cpu" and tiny.precision == "fp32"
    t = tiny.embed_text(["a red chair", "a door", "a red chair", "x", "y"])
    assert t.shape == (5, 32) and t.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(t[0], t[2], atol=1e-6)
    assert np.abs(t[0] - t[1]).max() > 1e-3
    ims = images(7)
    e = tiny.embed_images(ims)  # batch_size 3: batches of 3, 3, 1
    assert e.shape == (7, 32) and e.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    one_by_one = np.concatenate([tiny.embed_images([im]) for im in ims])
    np.testing.assert_allclose(e, one_by_one, atol=1e-5)
    assert np.abs(e[0] - e[1]).max() > 1e-4
    assert tiny.embed_images([]).shape == (0, 32) and tiny.embed_text([]).shape == (0, 32)
    # greyscale / RGBA inputs go through open_clip's RGB preprocessing
    assert tiny.embed_images([ims[0].convert("L"), ims[0].convert("RGBA")]).shape == (2, 32)
    with pytest.raises(EncoderError, match="expected a PIL image"):
        tiny.embed_images(["not an image"])
    d = tiny.describe()
    assert d["random_weights"] is True and d["weights"].startswith("random")


def test_random_weights_are_reproducible(tiny, allow_random):
    again = OpenClipEncoder.from_id(TINY)
    ims = images(2)
    np.testing.assert_allclose(tiny.embed_images(ims), again.embed_images(ims), atol=1e-6)
    # ... and building them does not disturb the global torch RNG
    torch.manual_seed(5)
    a = torch.rand(3)
    torch.manual_seed(5)
    OpenClipEncoder.from_id(TINY)
    assert torch.equal(torch.rand(3), a)


def test_checkpoint_files_load_safely(tiny, tmp_path, monkeypatch):
    from safetensors.torch import save_file

    g = torch.Generator().manual_seed(1)
    sd = {k: (v + 0.05 * torch.randn(v.shape, generator=g) if v.is_floating_point() else v).contiguous()
          for k, v in tiny._model.state_dict().items()}
    tiny._model.load_state_dict(sd)  # the "trained" model
    ims, texts = images(3), ["a sofa", "a plant"]
    want_i, want_t = tiny.embed_images(ims), tiny.embed_text(texts)

    st = tmp_path / "open_clip_model.safetensors"
    save_file(sd, str(st))
    enc = OpenClipEncoder.from_id("open_clip:lamp-tiny:trained", checkpoint=st)
    assert enc.random_weights is False and enc.checkpoint == str(st)
    np.testing.assert_allclose(enc.embed_images(ims), want_i, atol=1e-5)
    np.testing.assert_allclose(enc.embed_text(texts), want_t, atol=1e-5)

    # a directory holding the file, via the environment variable
    monkeypatch.setenv(clip.ENV_CHECKPOINT, str(tmp_path))
    enc2 = OpenClipEncoder.from_id("open_clip:lamp-tiny:trained")
    np.testing.assert_allclose(enc2.embed_images(ims), want_i, atol=1e-5)
    monkeypatch.delenv(clip.ENV_CHECKPOINT)

    pt = tmp_path / "plain.pt"
    torch.save({"state_dict": sd}, pt)
    np.testing.assert_allclose(OpenClipEncoder.from_id("open_clip:lamp-tiny:t", checkpoint=pt).embed_images(ims),
                               want_i, atol=1e-5)

    evil = tmp_path / "evil.pt"
    torch.save({"state_dict": sd, "payload": Opaque()}, evil)
    with pytest.raises(EncoderError, match="refusing to load.*weights_only=True"):
        OpenClipEncoder.from_id("open_clip:lamp-tiny:t", checkpoint=evil)

    partial = dict(sd)
    partial.pop(next(iter(partial)))
    bad = tmp_path / "partial.safetensors"
    save_file(partial, str(bad))
    with pytest.raises(EncoderError, match="does not match the architecture 'lamp-tiny'"):
        OpenClipEncoder.from_id("open_clip:lamp-tiny:t", checkpoint=bad)

    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 20)
    with pytest.raises(EncoderError, match="cannot read checkpoint"):
        OpenClipEncoder.from_id("open_clip:lamp-tiny:t", checkpoint=junk)


def test_registry_resolves_open_clip_ids(allow_random):
    from lamp_core.encoders import ImageEncoder, get_encoder

    enc = get_encoder(TINY)
    assert isinstance(enc, OpenClipEncoder) and isinstance(enc, ImageEncoder)
    assert get_encoder(TINY) is enc


def test_vit_b_32_random_builds_quickly(allow_random):
    t = time.perf_counter()
    enc = OpenClipEncoder.from_id("open_clip:ViT-B-32:random")
    assert time.perf_counter() - t < 30
    assert enc.dim == 512
    e = enc.embed_images(images(2, size=(300, 200)))
    assert e.shape == (2, 512)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a CPU-only machine")
def test_cuda_unavailable_is_a_clear_error(allow_random):
    with pytest.raises(EncoderError, match="CUDA is not available.*--device cpu"):
        OpenClipEncoder.from_id(TINY, device="cuda")
    assert OpenClipEncoder.from_id(TINY, device="auto").device == "cpu"


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_fp16_matches_cpu(allow_random):
    cpu = OpenClipEncoder.from_id("open_clip:ViT-B-32:random", device="cpu")
    gpu = OpenClipEncoder.from_id("open_clip:ViT-B-32:random", device="cuda")
    assert gpu.precision == "fp16"
    ims = images(5, size=(320, 240))
    a, b = cpu.embed_images(ims), gpu.embed_images(ims)
    assert b.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-4)
    assert (np.sum(a * b, axis=1) > 0.99).all()
    t = ["a red chair", "a glass door"]
    assert (np.sum(cpu.embed_text(t) * gpu.embed_text(t), axis=1) > 0.99).all()
