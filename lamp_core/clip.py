"""open_clip image + text encoder for real images.

Encoder ids are ``open_clip:<model>:<pretrained>``, e.g.
``open_clip:ViT-B-32:laion2b_s34b_b79k`` (512-d). The preprocessing (resize, crop,
mean/std) is open_clip's own, from ``create_model_and_transforms`` with the pretrained
tag's settings.

Where the weights come from, in this order:

1. pretrained tag ``random``: random weights (seeded, so reproducible), allowed only when
   ``LAMP_ALLOW_RANDOM_WEIGHTS=1`` — for tests and CI, never for a real map.
2. a local checkpoint file: the ``checkpoint`` argument (``--clip-checkpoint``) or
   ``LAMP_CLIP_CHECKPOINT``. Loaded safely: ``.safetensors`` with safetensors, anything
   else with ``torch.load(weights_only=True)`` (no pickled code runs). A directory is
   searched for open_clip's usual file names (``open_clip_model.safetensors`` first).
3. the tag's file in the local Hugging Face cache (looked up with
   ``local_files_only=True``: no network) or in open_clip's URL cache ``~/.cache/clip``.
4. a download through open_clip's normal sources, only when ``LAMP_CLIP_ALLOW_DOWNLOAD=1``.

Otherwise construction fails at once with :class:`~lamp_core.errors.EncoderError` naming
what was looked for and how to provide it. Without ``LAMP_CLIP_ALLOW_DOWNLOAD=1``,
``HF_HUB_OFFLINE=1`` is set (unless the user set it) so no library waits on the network.

Device: ``"cpu"`` (fp32), ``"cuda"``/``"cuda:N"`` (fp16 weights, fp32 outputs), ``"mps"``
(fp32) or ``"auto"`` (CUDA when available, else CPU).

The model ``lamp-tiny`` (``open_clip:lamp-tiny:random``) is a 32-d, two-layer
architecture registered with open_clip on first use, for fast tests and smoke runs; it
only has random weights.
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np

from .errors import EncoderError

log = logging.getLogger(__name__)

PREFIX = "open_clip"
ENV_CHECKPOINT = "LAMP_CLIP_CHECKPOINT"
"""Environment variable naming a local open_clip checkpoint (file or directory)."""
ENV_ALLOW_DOWNLOAD = "LAMP_CLIP_ALLOW_DOWNLOAD"
"""Set to ``1`` to let open_clip download weights (Hugging Face hub or URL)."""
ENV_ALLOW_RANDOM = "LAMP_ALLOW_RANDOM_WEIGHTS"
"""Set to ``1`` to allow the pretrained tag ``random`` (tests only)."""
RANDOM_TAG = "random"
RANDOM_SEED = 0
DEFAULT_CLIP_ID = "open_clip:ViT-B-32:laion2b_s34b_b79k"

TINY_MODEL = "lamp-tiny"
TINY_MODEL_CFG: dict[str, Any] = {
    "embed_dim": 32,
    "vision_cfg": {"image_size": 64, "layers": 2, "width": 64, "patch_size": 8, "pool_type": "avg"},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2},
}
"""open_clip config of ``lamp-tiny``: 32-d output, two layers per tower, 64-px images in
8-px patches. Average pooling of the patch tokens keeps random-weight embeddings of
different images far apart (a random class token makes them all nearly parallel)."""

_CHECKPOINT_NAMES = ("open_clip_model.safetensors", "open_clip_pytorch_model.safetensors",
                     "model.safetensors", "open_clip_pytorch_model.bin", "pytorch_model.bin",
                     "open_clip_pytorch_model.pth", "model.pth")
_TINY_LOCK = threading.Lock()


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def parse_clip_id(encoder_id: str) -> tuple[str, str]:
    """``open_clip:<model>:<pretrained>`` -> ``(model, pretrained)``."""
    if not isinstance(encoder_id, str) or not encoder_id.startswith(PREFIX + ":"):
        raise EncoderError(f"not an open_clip encoder id: {encoder_id!r}; "
                           f"expected 'open_clip:<model>:<pretrained>', e.g. {DEFAULT_CLIP_ID!r}")
    rest = encoder_id[len(PREFIX) + 1:]
    model, sep, pretrained = rest.rpartition(":")
    if not sep or not model or not pretrained:
        raise EncoderError(f"bad open_clip encoder id {encoder_id!r}: expected "
                           f"'open_clip:<model>:<pretrained>', e.g. {DEFAULT_CLIP_ID!r} "
                           f"(or 'open_clip:<model>:random' for test weights)")
    return model, pretrained


def _ensure_tiny_registered() -> None:
    import open_clip

    with _TINY_LOCK:
        if TINY_MODEL in open_clip.list_models():
            return
        with tempfile.TemporaryDirectory(prefix="lamp-openclip-cfg-") as d:
            p = Path(d) / f"{TINY_MODEL}.json"
            p.write_text(json.dumps(TINY_MODEL_CFG))
            open_clip.add_model_config(p)


def resolve_device(device: str) -> str:
    """``"auto"`` -> ``"cuda"`` when available else ``"cpu"``; reject unavailable CUDA."""
    import torch

    dev = (device or "cpu").strip().lower()
    if dev == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if dev.startswith("cuda"):
        if not torch.cuda.is_available():
            raise EncoderError(f"device {device!r} requested but CUDA is not available on this "
                               f"machine; use --device cpu (or auto)")
        return dev
    if dev == "mps":
        if not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
            raise EncoderError(f"device {device!r} requested but Apple MPS is not available; use --device cpu")
        return dev
    if dev != "cpu":
        raise EncoderError(f"unknown device {device!r}; use 'cpu', 'cuda', 'cuda:N', 'mps' or 'auto'")
    return dev


def _find_in_dir(d: Path) -> Path | None:
    for name in _CHECKPOINT_NAMES:
        if (d / name).is_file():
            return d / name
    found = sorted(d.glob("*.safetensors")) + sorted(d.glob("*.bin")) + sorted(d.glob("*.pt*"))
    return found[0] if len(found) == 1 else None


def _how_to_provide(encoder_id: str, tag_cfg: dict[str, Any]) -> str:
    hub = str(tag_cfg.get("hf_hub", "") or "").rstrip("/")
    src = ""
    if hub:
        parts = hub.split("/")
        repo = "/".join(parts[:2])
        fname = parts[2] if len(parts) > 2 else "open_clip_model.safetensors"
        src = f" (the file {fname} of the Hugging Face repo {repo})"
    elif tag_cfg.get("url"):
        src = f" (downloadable from {tag_cfg['url']})"
    return (f"Provide the weights of {encoder_id}{src}: set "
            f"{ENV_CHECKPOINT}=/path/to/open_clip_model.safetensors or pass "
            f"--clip-checkpoint /path/to/open_clip_model.safetensors; or, on a machine with "
            f"network access, set {ENV_ALLOW_DOWNLOAD}=1 to let open_clip download them.")


def _cached_tag_file(tag_cfg: dict[str, Any], cache_dir: str | None) -> tuple[Path | None, list[str]]:
    """Look for the tag's weights in local caches only. Returns (path, places looked)."""
    looked: list[str] = []
    hub = str(tag_cfg.get("hf_hub", "") or "")
    if hub:
        try:
            from huggingface_hub import constants as hf_constants
            from huggingface_hub import hf_hub_download
        except ImportError:  # pragma: no cover - huggingface_hub ships with open_clip
            hf_hub_download = None
            hf_constants = None
        model_id, filename = os.path.split(hub)
        names = ([filename[:-4] + ".safetensors"] if filename.endswith((".bin", ".pth")) else []) + \
            ([filename] if filename else ["open_clip_model.safetensors", "open_clip_pytorch_model.bin"])
        where = cache_dir or (hf_constants.HF_HUB_CACHE if hf_constants else "~/.cache/huggingface/hub")
        for name in names:
            looked.append(f"{model_id}/{name} in the Hugging Face cache {where}")
            if hf_hub_download is None:
                continue
            try:
                return Path(hf_hub_download(model_id, name, cache_dir=cache_dir,
                                            local_files_only=True)), looked
            except Exception:  # noqa: BLE001 - any miss means "not cached"
                continue
    url = str(tag_cfg.get("url", "") or "")
    if url:
        d = Path(cache_dir) if cache_dir else Path("~/.cache/clip").expanduser()
        p = d / os.path.basename(url)
        looked.append(str(p))
        if p.is_file():
            return p, looked
    return None, looked


def resolve_weights(model: str, pretrained: str, *, checkpoint: str | os.PathLike | None = None,
                    cache_dir: str | None = None, allow_download: bool | None = None) -> tuple[Path | None, str]:
    """Decide where the weights of ``open_clip:<model>:<pretrained>`` come from.

    Returns ``(local file or None, description)``; ``None`` means "download through
    open_clip" (only returned when downloads are allowed). Raises :class:`EncoderError`
    without touching the network when nothing local is found and downloads are off.
    """
    from open_clip.pretrained import get_pretrained_cfg, list_pretrained_tags_by_model

    encoder_id = f"{PREFIX}:{model}:{pretrained}"
    tag_cfg = get_pretrained_cfg(model, pretrained) or {}
    explicit = checkpoint is not None
    if checkpoint is None and os.environ.get(ENV_CHECKPOINT, "").strip():
        checkpoint = os.environ[ENV_CHECKPOINT].strip()
    if checkpoint is not None:
        how = "--clip-checkpoint" if explicit else f"${ENV_CHECKPOINT}"
        p = Path(checkpoint).expanduser()
        if p.is_dir():
            f = _find_in_dir(p)
            if f is None:
                raise EncoderError(
                    f"{encoder_id}: checkpoint directory {p} (from {how}) holds none of "
                    f"{list(_CHECKPOINT_NAMES)}. " + _how_to_provide(encoder_id, tag_cfg))
            return f, f"checkpoint {f}"
        if not p.is_file():
            raise EncoderError(f"{encoder_id}: checkpoint file {p} (from {how}) does not exist. "
                               + _how_to_provide(encoder_id, tag_cfg))
        return p, f"checkpoint {p}"
    if not tag_cfg:
        tags = list_pretrained_tags_by_model(model)
        raise EncoderError(
            f"{encoder_id}: {pretrained!r} is not a known open_clip pretrained tag for {model!r} "
            f"(known: {tags}) and no checkpoint file was given; pass --clip-checkpoint FILE or set "
            f"{ENV_CHECKPOINT}=/path/to/open_clip_model.safetensors")
    found, looked = _cached_tag_file(tag_cfg, cache_dir)
    if found is not None:
        return found, f"cached {found}"
    if allow_download is None:
        allow_download = _env_flag(ENV_ALLOW_DOWNLOAD)
    if allow_download:
        return None, f"download of tag {pretrained!r}"
    raise EncoderError(
        f"no weights for {encoder_id}: no checkpoint given (--clip-checkpoint / {ENV_CHECKPOINT} unset), "
        f"not found locally (looked for {'; '.join(looked) or 'nothing'}), and downloading is off "
        f"({ENV_ALLOW_DOWNLOAD} is not 1). " + _how_to_provide(encoder_id, tag_cfg))


class OpenClipEncoder:
    """An open_clip model as a LAMP image + text encoder.

    ``embed_text`` / ``embed_images`` return ``[M, dim]`` float32 unit rows, computed in
    batches of ``batch_size``. Thread-safe (one forward pass at a time).
    """

    def __init__(self, model_name: str, pretrained: str, *, device: str = "cpu",
                 checkpoint: str | os.PathLike | None = None, batch_size: int = 64,
                 cache_dir: str | None = None, allow_download: bool | None = None,
                 allow_random: bool | None = None):
        if not isinstance(batch_size, int) or batch_size <= 0:
            raise EncoderError(f"batch_size = {batch_size!r}: must be a positive integer")
        self.id = f"{PREFIX}:{model_name}:{pretrained}"
        self.model_name = model_name
        self.pretrained = pretrained
        self.batch_size = batch_size
        self.device = resolve_device(device)
        if allow_download is None:
            allow_download = _env_flag(ENV_ALLOW_DOWNLOAD)
        if not allow_download:
            os.environ.setdefault("HF_HUB_OFFLINE", "1")
        try:
            import open_clip
            import torch
        except ImportError as e:  # pragma: no cover - packaging error
            raise EncoderError(f"{self.id} needs the package open_clip_torch: {e}") from e
        self._torch = torch
        if model_name == TINY_MODEL:
            _ensure_tiny_registered()
        if model_name not in open_clip.list_models():
            raise EncoderError(f"{self.id}: unknown open_clip model {model_name!r}; "
                               f"e.g. ViT-B-32, ViT-B-16, ViT-L-14 (see open_clip.list_models())")

        self.random_weights = pretrained == RANDOM_TAG
        """True when the weights are random (test opt-in); such embeddings mean nothing."""
        weights: Path | None = None
        if self.random_weights:
            if allow_random is None:
                allow_random = _env_flag(ENV_ALLOW_RANDOM)
            if not allow_random:
                raise EncoderError(
                    f"{self.id}: random weights are for tests only; set {ENV_ALLOW_RANDOM}=1 to allow "
                    f"them, or use real weights, e.g. {DEFAULT_CLIP_ID} with --clip-checkpoint FILE")
            self.weights_source = f"random (seed {RANDOM_SEED})"
        else:
            weights, self.weights_source = resolve_weights(
                model_name, pretrained, checkpoint=checkpoint, cache_dir=cache_dir,
                allow_download=allow_download)
        """Where the weights came from (file path, cache, download or random)."""
        self.checkpoint = str(weights) if weights is not None else None

        from open_clip.pretrained import get_pretrained_cfg

        tag_cfg = {} if self.random_weights else (get_pretrained_cfg(model_name, pretrained) or {})
        kw: dict[str, Any] = {}
        for src, dst in (("mean", "image_mean"), ("std", "image_std"),
                         ("interpolation", "image_interpolation"), ("resize_mode", "image_resize_mode")):
            if tag_cfg.get(src) is not None:
                kw[dst] = tag_cfg[src]
        if tag_cfg.get("quick_gelu"):
            kw["force_quick_gelu"] = True
        precision = "fp16" if self.device.startswith("cuda") else "fp32"
        self.precision = precision
        build = dict(model_name=model_name, precision=precision, device=self.device,
                     pretrained_image=False, pretrained_text=False, cache_dir=cache_dir,
                     weights_only=True, **kw)
        try:
            if self.random_weights:
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(RANDOM_SEED)
                    model, _, preprocess = open_clip.create_model_and_transforms(pretrained=None, **build)
            elif weights is None:  # download allowed and nothing local
                model, _, preprocess = open_clip.create_model_and_transforms(pretrained=pretrained, **build)
            else:
                model, _, preprocess = open_clip.create_model_and_transforms(pretrained=None, **build)
                self._load_weights(model, weights)
        except EncoderError:
            raise
        except Exception as e:  # noqa: BLE001 - any failure to build is an encoder error
            raise EncoderError(f"{self.id}: could not build the open_clip model ({self.weights_source}): "
                               f"{type(e).__name__}: {e}") from e
        model.eval()
        self._model = model
        self._preprocess = preprocess
        try:
            self._tokenizer = open_clip.get_tokenizer(model_name, cache_dir=cache_dir)
        except Exception as e:  # noqa: BLE001
            raise EncoderError(f"{self.id}: could not load the tokenizer of {model_name!r} offline: {e}. "
                               f"Set {ENV_ALLOW_DOWNLOAD}=1 on a machine with network to fetch it once.") from e
        cfg = open_clip.get_model_config(model_name) or {}
        dim = cfg.get("embed_dim")
        if not isinstance(dim, int):
            with torch.no_grad():
                dim = int(self._encode_text_batch(["probe"]).shape[1])
        self.dim = int(dim)
        self._lock = threading.Lock()
        log.info("open_clip encoder %s on %s (%s), weights: %s", self.id, self.device, precision,
                 self.weights_source)

    @classmethod
    def from_id(cls, encoder_id: str, device: str = "cpu", checkpoint: str | os.PathLike | None = None,
                **kwargs: Any) -> "OpenClipEncoder":
        """Build from ``open_clip:<model>:<pretrained>`` (see the module docstring for weights)."""
        model, pretrained = parse_clip_id(encoder_id)
        return cls(model, pretrained, device=device, checkpoint=checkpoint, **kwargs)

    def _load_weights(self, model, path: Path) -> None:
        from open_clip.factory import load_checkpoint

        try:
            incompatible = load_checkpoint(model, str(path), strict=True, weights_only=True, device="cpu")
        except pickle.UnpicklingError as e:
            raise EncoderError(
                f"{self.id}: refusing to load {path}: it is not a plain tensor checkpoint "
                f"(torch.load(weights_only=True) rejected it: {e}). Use the safetensors file "
                f"(open_clip_model.safetensors) or a state_dict saved with torch.save.") from e
        except RuntimeError as e:
            msg = str(e)
            if "Missing key" in msg or "Unexpected key" in msg or "size mismatch" in msg:
                raise EncoderError(f"{self.id}: checkpoint {path} does not match the architecture "
                                   f"{self.model_name!r}: {msg[:600]}") from e
            raise EncoderError(f"{self.id}: cannot read checkpoint {path}: {msg[:600]}") from e
        except Exception as e:  # noqa: BLE001 - corrupt file, bad header, ...
            raise EncoderError(f"{self.id}: cannot read checkpoint {path}: {type(e).__name__}: {e}") from e
        if incompatible and (getattr(incompatible, "missing_keys", None) or
                             getattr(incompatible, "unexpected_keys", None)):
            raise EncoderError(f"{self.id}: checkpoint {path} does not match {self.model_name!r}: "
                               f"{incompatible}")

    # -- encoding -------------------------------------------------------------------------

    def _finish(self, feats) -> np.ndarray:
        torch = self._torch
        feats = feats.float()
        feats = torch.nn.functional.normalize(feats, dim=-1)
        out = feats.cpu().numpy().astype(np.float32)
        if not np.isfinite(out).all():
            raise EncoderError(f"{self.id}: the model produced non-finite embeddings "
                               f"({self.precision} on {self.device})")
        return out

    def _encode_text_batch(self, texts: list[str]) -> np.ndarray:
        tokens = self._tokenizer(texts).to(self.device)  # [B, context_length]
        return self._finish(self._model.encode_text(tokens))  # [B, dim]

    def embed_text(self, texts: list[str]) -> np.ndarray:
        """``[M, dim]`` float32 unit rows for ``texts``."""
        if isinstance(texts, str):
            texts = [texts]
        texts = list(texts)
        if not texts:
            return np.zeros((0, self.dim), np.float32)
        out = []
        with self._lock, self._torch.no_grad():
            for i in range(0, len(texts), self.batch_size):
                out.append(self._encode_text_batch(texts[i:i + self.batch_size]))
        return np.concatenate(out, axis=0)

    def embed_images(self, images: list) -> np.ndarray:
        """PIL images -> ``[M, dim]`` float32 unit rows (open_clip's preprocessing)."""
        from PIL import Image

        if isinstance(images, Image.Image):
            images = [images]
        images = list(images)
        if not images:
            return np.zeros((0, self.dim), np.float32)
        dtype = self._torch.float16 if self.precision == "fp16" else self._torch.float32
        out = []
        with self._lock, self._torch.no_grad():
            for i in range(0, len(images), self.batch_size):
                batch = []
                for j, im in enumerate(images[i:i + self.batch_size]):
                    if not isinstance(im, Image.Image):
                        raise EncoderError(f"embed_images: item {i + j} is {type(im).__name__}, "
                                           f"expected a PIL image")
                    batch.append(self._preprocess(im.convert("RGB")))  # [3, H, W]
                x = self._torch.stack(batch).to(self.device, dtype=dtype)  # [B, 3, H, W]
                out.append(self._finish(self._model.encode_image(x)))  # [B, dim]
        return np.concatenate(out, axis=0)

    def describe(self) -> dict[str, Any]:
        """JSON-able summary (recorded in bundles and logs)."""
        return {"id": self.id, "dim": self.dim, "device": self.device, "precision": self.precision,
                "weights": self.weights_source, "random_weights": self.random_weights}
