"""The implicit language field ``F(pose) -> vMF(μ, κ)``.

A small NeRF-style MLP maps a camera pose ``[tx, ty, tz, qx, qy, qz, qw]``
(``T_world_camera``, quaternion scalar last) to a von Mises–Fisher distribution over
the embedding sphere: mean direction ``μ`` (what a camera at that pose would see, in
the encoder's embedding space) and concentration ``κ`` (how sure the field is).

Inputs:
- position, normalised per axis as ``(p − pos_offset) / pos_scale`` (see
  ``bounds_normalisation``) so the capture lies in about [−1, 1], then a NeRF
  positional encoding ``[p, sin(2^k π p), cos(2^k π p)]``, k < ``pos_freqs``;
- orientation through the 9 entries of the rotation matrix of the (normalised)
  quaternion. They are quadratic in ``q``, so ``q`` and ``−q`` give bit-identical
  inputs and outputs (one rotation, one answer). They get their own, lower-frequency
  encoding (``rot_freqs``).

The encoding is ``[p (3), r (9), sin(2^k π ·), cos(2^k π ·)]``, every octave of every
input, built with one matrix product so the planner's many small-batch calls stay cheap.

The MLP (ReLU, ``depth`` layers of width ``hidden``) concatenates the encoding back in
at layer ``skip_at``. Heads: ``μ = normalize(W_μ h)``, ``ℓ = log κ = ℓmin + (ℓmax−ℓmin)·
sigmoid(w·h + b)`` with ``b`` set so that κ ≈ ``init_kappa`` (default: ``dim``) at init.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from .config import is_int, require, require_int
from .errors import BundleError, ConfigError, QueryError
from .vmf import MIN_DIM

FIELD_ARCH = "lamp-field/2"
"""Architecture tag written by ``describe`` and checked by ``from_description``. ``/2`` added the
floor-plane feature grid (``grid_*``) and fp16 weights at rest; ``/1`` fields still load."""
MIXTURE_ARCH = "lamp-field/3"
"""Tag of a field with a vMF mixture head (``components > 1``; ``lamp_core.mixture``). A
one-component field keeps writing ``/2`` without the ``components`` key, byte for byte as before."""
READABLE_ARCHS = ("lamp-field/1", FIELD_ARCH, MIXTURE_ARCH)


@dataclass(frozen=True)
class FieldConfig:
    """Architecture of a ``LanguageField``."""

    dim: int
    """Output embedding dimension d (that of the encoder: 512 for CLIP ViT-B/32, 384 for MiniLM)."""
    hidden: int = 256
    """Width of every hidden layer."""
    depth: int = 8
    """Number of hidden layers."""
    skip_at: int | None = 4
    """Hidden layer (1 ≤ skip_at < depth) whose input is concatenated with the encoding; None: no skip."""
    pos_freqs: int = 10
    """Octaves of the positional encoding of the normalised position (0: raw position only)."""
    rot_freqs: int = 4
    """Octaves of the encoding of the rotation-matrix entries (0: raw entries only)."""
    log_kappa_min: float = math.log(1e-2)
    """Lower bound of ℓ = log κ."""
    log_kappa_max: float = math.log(1e5)
    """Upper bound of ℓ = log κ."""
    init_kappa: float | None = None
    """κ everywhere at initialisation; None means κ ≈ dim."""
    grid_levels: int = 0
    """Levels of the multi-resolution feature grid over the floor plane (x, y), Instant-NGP style,
    whose interpolated features join the encoding; 0: none (the pure NeRF encoding)."""
    grid_features: int = 4
    """Features per grid level."""
    grid_log2_size: int = 14
    """log2 of the largest table of one level: finer levels with more cells are hashed into it."""
    grid_coarsest_m: float = 16.0
    """Cell size (m) of the coarsest grid level."""
    grid_finest_m: float = 1.0
    """Cell size (m) of the finest grid level (levels are geometric in between)."""
    components: int = 1
    """vMF mixture components per pose (``lamp_core.mixture``): C mean directions with their own κ
    and softmax weights, trained on the mixture likelihood; a query scores a pose by its best
    component. 1: the single vMF of the paper."""

    def __post_init__(self) -> None:
        c = "FieldConfig"

        require(is_int(self.dim) and self.dim >= MIN_DIM, c, "dim", self.dim,
                f"must be an integer >= {MIN_DIM} (the vMF loss needs d >= {MIN_DIM})")
        require_int(self, "hidden", "depth")
        require(self.skip_at is None or (is_int(self.skip_at) and 1 <= self.skip_at < self.depth),
                c, "skip_at", self.skip_at, f"must be None or an integer in [1, depth={self.depth})")
        require(is_int(self.pos_freqs) and 0 <= self.pos_freqs <= 16, c, "pos_freqs", self.pos_freqs,
                "must be an integer in [0, 16]")
        require(is_int(self.rot_freqs) and 0 <= self.rot_freqs <= 16, c, "rot_freqs", self.rot_freqs,
                "must be an integer in [0, 16]")
        for f in ("log_kappa_min", "log_kappa_max"):
            v = getattr(self, f)
            require(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
                    c, f, v, "must be a finite number")
        require(self.log_kappa_max > self.log_kappa_min, c, "log_kappa_max", self.log_kappa_max,
                f"must be > log_kappa_min = {self.log_kappa_min}")
        require(self.log_kappa_max <= math.log(1e7), c, "log_kappa_max", self.log_kappa_max,
                "must be <= log(1e7)")
        require(is_int(self.grid_levels) and 0 <= self.grid_levels <= 24, c, "grid_levels", self.grid_levels,
                "must be an integer in [0, 24]")
        require_int(self, "grid_features")
        require(is_int(self.components) and 1 <= self.components <= 8, c, "components", self.components,
                "must be an integer in [1, 8]")
        require(is_int(self.grid_log2_size) and 8 <= self.grid_log2_size <= 24, c, "grid_log2_size",
                self.grid_log2_size, "must be an integer in [8, 24]")
        for f in ("grid_coarsest_m", "grid_finest_m"):
            v = getattr(self, f)
            require(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0,
                    c, f, v, "must be a finite number > 0")
        require(self.grid_finest_m <= self.grid_coarsest_m, c, "grid_finest_m", self.grid_finest_m,
                f"must be <= grid_coarsest_m = {self.grid_coarsest_m}")
        if self.init_kappa is not None:
            ok = isinstance(self.init_kappa, (int, float)) and math.isfinite(self.init_kappa) and self.init_kappa > 0
            require(ok and self.log_kappa_min < math.log(self.init_kappa) < self.log_kappa_max,
                    c, "init_kappa", self.init_kappa,
                    f"must be None or a number strictly between exp(log_kappa_min) = {math.exp(self.log_kappa_min):g} "
                    f"and exp(log_kappa_max) = {math.exp(self.log_kappa_max):g}")
        else:
            require(self.log_kappa_min < math.log(self.dim) < self.log_kappa_max, c, "init_kappa", None,
                    f"the default κ = dim = {self.dim} lies outside the κ bounds; set init_kappa")

    @property
    def initial_kappa(self) -> float:
        """κ at initialisation (``init_kappa`` or ``dim``)."""
        return float(self.dim) if self.init_kappa is None else float(self.init_kappa)

    @property
    def encoding_dim(self) -> int:
        """Width of the input encoding: 3·(1 + 2·pos_freqs) + 9·(1 + 2·rot_freqs) + grid features."""
        return 3 * (1 + 2 * self.pos_freqs) + 9 * (1 + 2 * self.rot_freqs) + self.grid_levels * self.grid_features


FIELD_PRESETS: dict[str, dict[str, Any]] = {
    "tiny": dict(hidden=128, depth=4, skip_at=2, pos_freqs=6, rot_freqs=3),
    "small": dict(hidden=256, depth=4, skip_at=2, pos_freqs=8, rot_freqs=4),
    "default": dict(hidden=256, depth=8, skip_at=4, pos_freqs=10, rot_freqs=4),
    # Local features: a hashed multi-resolution grid over the floor plane (16 m .. 1 m cells) with a
    # small MLP head; low-frequency NeRF encoding of position and the rotation encoding as before.
    "grid": dict(hidden=256, depth=3, skip_at=None, pos_freqs=4, rot_freqs=4, grid_levels=8,
                 grid_features=4, grid_log2_size=14, grid_coarsest_m=16.0, grid_finest_m=1.0),
}
"""Named architectures (everything but ``dim``, which comes from the encoder); see ``field_preset``.
``tiny`` is for tests, ``small`` for fast planning on CPU, ``default`` the NeRF-like 8×256."""


def field_preset(name: str, dim: int, **overrides: Any) -> FieldConfig:
    """``FieldConfig`` of preset ``name`` for embedding dimension ``dim``, with ``overrides`` applied."""
    require(name in FIELD_PRESETS, "FieldConfig", "preset", name, f"must be one of {sorted(FIELD_PRESETS)}")
    return FieldConfig(dim=dim, **{**FIELD_PRESETS[name], **overrides})


def bounds_normalisation(positions: np.ndarray, margin: float = 0.1,
                         min_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis ``(offset [3], scale [3])`` with ``(p − offset)/scale`` in about [−1, 1].

    ``offset`` is the centre of the bounding box of ``positions [N, 3]``; ``scale`` is its
    half-extent enlarged by ``margin`` (0.1: 10 %), at least ``min_scale`` (metres), so a
    flat capture (every camera at one height) does not blow up the z axis.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ConfigError(f"bounds_normalisation: positions must be [N, 3] with N >= 1, got {p.shape}")
    if not np.isfinite(p).all():
        bad = int(np.argwhere(~np.isfinite(p))[0, 0])
        raise ConfigError(f"bounds_normalisation: position row {bad} is not finite: {p[bad].tolist()}")
    require(math.isfinite(margin) and margin >= 0, "bounds_normalisation", "margin", margin, "must be >= 0")
    require(math.isfinite(min_scale) and min_scale > 0, "bounds_normalisation", "min_scale", min_scale,
            "must be > 0")
    lo, hi = p.min(0), p.max(0)
    offset = 0.5 * (lo + hi)
    scale = np.maximum(0.5 * (hi - lo) * (1.0 + margin), min_scale)
    return offset, scale


def _quat_products_to_matrix() -> torch.Tensor:
    """``[16, 9]``: rotation-matrix entries (row-major) as a linear map of the outer product
    ``q qᵀ`` (flattened, order x, y, z, w) of a unit quaternion."""
    m = torch.zeros(4, 4, 9, dtype=torch.float64)
    x, y, z, w = range(4)
    for entry, signs in ((0, (1, 1, -1, -1)), (4, (1, -1, 1, -1)), (8, (1, -1, -1, 1))):  # diagonal
        for axis, sign in zip((w, x, y, z), signs):
            m[axis, axis, entry] = sign
    for a, b, entry, sign in ((x, y, 1, 1), (w, z, 1, -1), (x, z, 2, 1), (w, y, 2, 1),
                              (x, y, 3, 1), (w, z, 3, 1), (y, z, 5, 1), (w, x, 5, -1),
                              (x, z, 6, 1), (w, y, 6, -1), (y, z, 7, 1), (w, x, 7, 1)):
        m[a, b, entry] += sign  # 2·q_a·q_b = q_a·q_b + q_b·q_a
        m[b, a, entry] += sign
    return m.reshape(16, 9)


_QQ_TO_R = _quat_products_to_matrix()


def quat_to_matrix_entries(q: torch.Tensor) -> torch.Tensor:
    """``[N, 4]`` xyzw (any norm > 0) -> ``[N, 9]`` row-major rotation matrix entries.

    Every entry is a linear combination of products ``q_i·q_j`` of the normalised
    quaternion, so ``q`` and ``−q`` give bit-identical results. Differentiable (the
    planner back-propagates to ``q``); a few large ops rather than many small ones,
    because the planner calls this on small batches many times.
    """
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # [N, 4]
    qq = (q[:, :, None] * q[:, None, :]).flatten(1)  # [N, 16]
    return qq @ _QQ_TO_R.to(dtype=q.dtype, device=q.device)  # [N, 9]


def _frequency_matrix(pos_freqs: int, rot_freqs: int) -> torch.Tensor:
    """``[12, 3·Lp + 9·Lr]``: maps ``[p (3), r (9)]`` to every ``2^k·π·x`` of the encoding."""
    cols = [(i, k) for i in range(3) for k in range(pos_freqs)] + \
           [(3 + i, k) for i in range(9) for k in range(rot_freqs)]
    b = torch.zeros(12, len(cols), dtype=torch.float32)
    for j, (i, k) in enumerate(cols):
        b[i, j] = math.pi * 2.0 ** k
    return b


class FloorGrid(nn.Module):
    """Multi-resolution feature grid over the floor plane (x, y), bilinearly interpolated.

    Level ``l`` has square cells of ``cell_m[l]`` metres (geometric from ``grid_coarsest_m`` to
    ``grid_finest_m``) over the normalised extent ``[−1, 1]²`` (``2·pos_scale`` metres per axis). A
    level whose ``(nx+1)·(ny+1)`` corners fit in ``2^grid_log2_size`` entries is stored densely;
    finer levels are hashed into that many entries (the spatial hash of Instant-NGP, x·1 ⊕ y·2654435761).
    Positions outside the extent are clamped to its border. Differentiable in the position.
    """

    PRIME = 2654435761

    def __init__(self, cfg: FieldConfig, pos_scale: torch.Tensor):
        super().__init__()
        L = cfg.grid_levels
        extent = (2.0 * pos_scale[:2].double()).tolist()  # metres per axis
        if L > 1:
            ratio = (cfg.grid_finest_m / cfg.grid_coarsest_m) ** (1.0 / (L - 1))
            cells = [cfg.grid_coarsest_m * ratio ** i for i in range(L)]
        else:
            cells = [cfg.grid_finest_m]
        T = 2 ** cfg.grid_log2_size
        res, sizes, hashed = [], [], []
        for c in cells:
            nx, ny = (max(1, math.ceil(e / c)) for e in extent)
            dense = (nx + 1) * (ny + 1) <= T
            res.append((nx, ny))
            sizes.append((nx + 1) * (ny + 1) if dense else T)
            hashed.append(not dense)
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.register_buffer("res", torch.tensor(res, dtype=torch.float32), persistent=False)  # [L, 2]
        self.register_buffer("offsets", torch.as_tensor(offsets), persistent=False)  # [L]
        self.register_buffer("sizes", torch.tensor(sizes, dtype=torch.int64), persistent=False)  # [L]
        self.register_buffer("hashed", torch.tensor(hashed), persistent=False)  # [L]
        self.table = nn.Parameter(torch.empty(int(sum(sizes)), cfg.grid_features).uniform_(-1e-4, 1e-4))
        self.n_features = cfg.grid_features

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        """``p [N, ≥2]`` normalised positions -> ``[N, L·F]`` features."""
        u = ((p[:, None, :2] + 1.0) * 0.5).clamp(0.0, 1.0) * self.res  # [N, L, 2] in cells
        i0 = torch.minimum(u.floor(), self.res - 1)  # [N, L, 2]
        f = u - i0  # [N, L, 2] in [0, 1]
        i0 = i0.long()
        out = 0
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
            ix, iy = i0[..., 0] + dx, i0[..., 1] + dy  # [N, L]
            dense_idx = ix + iy * (self.res[:, 0].long() + 1)
            hash_idx = (ix ^ (iy * self.PRIME)) % self.sizes
            idx = torch.where(self.hashed, hash_idx, dense_idx) + self.offsets  # [N, L]
            wx = f[..., 0] if dx else 1 - f[..., 0]
            wy = f[..., 1] if dy else 1 - f[..., 1]
            out = out + (wx * wy)[..., None] * self.table[idx]  # [N, L, F]
        return out.flatten(1)


class LanguageField(nn.Module):
    """``F(pose) -> (μ, log κ)``; see the module docstring for the architecture.

    Args:
        cfg: architecture.
        pos_offset: ``[3]`` position subtracted before scaling (metres).
        pos_scale: ``[3]`` per-axis divisor (metres, > 0); see ``bounds_normalisation``.
    """

    def __init__(self, cfg: FieldConfig, pos_offset: np.ndarray | torch.Tensor | list[float],
                 pos_scale: np.ndarray | torch.Tensor | list[float]):
        super().__init__()
        if not isinstance(cfg, FieldConfig):
            raise ConfigError(f"LanguageField: cfg must be a FieldConfig, got {type(cfg).__name__}")
        off = torch.as_tensor(np.asarray(pos_offset, dtype=np.float64), dtype=torch.float32)
        sc = torch.as_tensor(np.asarray(pos_scale, dtype=np.float64), dtype=torch.float32)
        require(off.shape == (3,) and bool(torch.isfinite(off).all()), "LanguageField", "pos_offset",
                off.tolist(), "must be 3 finite numbers")
        require(sc.shape == (3,) and bool(torch.isfinite(sc).all()) and bool((sc > 0).all()),
                "LanguageField", "pos_scale", sc.tolist(), "must be 3 finite numbers > 0")
        self.cfg = cfg
        self.register_buffer("pos_offset", off)  # [3]
        self.register_buffer("pos_scale", sc)  # [3]
        self.register_buffer("freqs", _frequency_matrix(cfg.pos_freqs, cfg.rot_freqs),
                             persistent=False)  # [12, 3·Lp + 9·Lr]
        self.grid = FloorGrid(cfg, sc) if cfg.grid_levels > 0 else None
        enc = cfg.encoding_dim
        layers = []
        for i in range(cfg.depth):
            fan_in = enc if i == 0 else cfg.hidden
            if cfg.skip_at is not None and i == cfg.skip_at:
                fan_in = cfg.hidden + enc
            layers.append(nn.Linear(fan_in, cfg.hidden))
        self.layers = nn.ModuleList(layers)
        C = cfg.components
        self.mu_head = nn.Linear(cfg.hidden, cfg.dim * C)
        self.kappa_head = nn.Linear(cfg.hidden, C)
        # Mixture weights: uniform at init (zero weight and bias); one component has no weight head.
        self.weight_head = nn.Linear(cfg.hidden, C) if C > 1 else None
        if self.weight_head is not None:
            nn.init.zeros_(self.weight_head.weight)
            nn.init.zeros_(self.weight_head.bias)
        # κ ≈ initial_kappa everywhere at init: zero weight, bias = logit of its place in [ℓmin, ℓmax].
        frac = (math.log(cfg.initial_kappa) - cfg.log_kappa_min) / (cfg.log_kappa_max - cfg.log_kappa_min)
        nn.init.zeros_(self.kappa_head.weight)
        nn.init.constant_(self.kappa_head.bias, math.log(frac / (1.0 - frac)))

    @property
    def device(self) -> torch.device:
        return self.pos_offset.device

    def encode(self, poses: torch.Tensor) -> torch.Tensor:
        """``poses [N, 7]`` -> input encoding ``[N, cfg.encoding_dim]`` (sign-invariant in q)."""
        p = (poses[:, :3] - self.pos_offset) / self.pos_scale  # [N, 3]
        r = quat_to_matrix_entries(poses[:, 3:7])  # [N, 9]
        x = torch.cat([p, r], dim=-1)  # [N, 12]
        xb = x @ self.freqs  # [N, F], every 2^k·π·x_i
        parts = [x, torch.sin(xb), torch.cos(xb)]  # [N, 12 + 2F]
        if self.grid is not None:
            parts.append(self.grid(p))  # [N, L·F]
        return torch.cat(parts, dim=-1)

    def _hidden(self, poses: torch.Tensor) -> torch.Tensor:
        if poses.ndim != 2 or poses.shape[1] != 7:
            raise QueryError(f"LanguageField.forward: poses must be [N, 7], got {tuple(poses.shape)}",
                             code="BAD_POSE")
        poses = poses.to(device=self.pos_offset.device, dtype=self.pos_offset.dtype)
        x = self.encode(poses)  # [N, E]
        h = x
        for i, layer in enumerate(self.layers):
            if i == self.cfg.skip_at:
                h = torch.cat([h, x], dim=-1)  # [N, hidden + E]
            h = torch.relu(layer(h))  # [N, hidden]
        return h

    def forward(self, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``poses [N, 7]`` (xyz + quaternion xyzw, any dtype) -> ``(μ [N, d] unit, log κ [N])``.

        Differentiable with respect to ``poses`` (the fine planner optimises them). A mixture
        field (``components > 1``) answers with each pose's dominant (highest-weight) component;
        :meth:`forward_mixture` gives all of them.
        """
        if self.weight_head is None:
            h = self._hidden(poses)
            mu = F.normalize(self.mu_head(h), dim=-1)  # [N, d]
            lo, hi = self.cfg.log_kappa_min, self.cfg.log_kappa_max
            log_kappa = lo + (hi - lo) * torch.sigmoid(self.kappa_head(h)[:, 0])  # [N]
            return mu, log_kappa
        mu, log_kappa, log_w = self.forward_mixture(poses)
        top = log_w.argmax(1)  # [N]
        rows = torch.arange(len(top), device=top.device)
        return mu[rows, top], log_kappa[rows, top]

    def forward_mixture(self, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``poses [N, 7]`` -> ``(μ [N, C, d] unit, log κ [N, C], log w [N, C])`` (C = 1: log w = 0)."""
        h = self._hidden(poses)
        C, d = self.cfg.components, self.cfg.dim
        mu = F.normalize(self.mu_head(h).reshape(-1, C, d), dim=-1)  # [N, C, d]
        lo, hi = self.cfg.log_kappa_min, self.cfg.log_kappa_max
        log_kappa = lo + (hi - lo) * torch.sigmoid(self.kappa_head(h))  # [N, C]
        log_w = torch.zeros_like(log_kappa) if self.weight_head is None else \
            torch.log_softmax(self.weight_head(h), dim=1)  # [N, C]
        return mu, log_kappa, log_w

    def predict_mixture(self, poses: np.ndarray, batch_size: int = 16384
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``poses [N, 7]`` numpy -> ``(μ [N, C, d], κ [N, C], w [N, C])`` float32, batched, without autograd."""
        arr = self._check_predict(poses, batch_size)
        C, d = self.cfg.components, self.cfg.dim
        out: list[list[np.ndarray]] = [[np.zeros((0, C, d), np.float32)], [np.zeros((0, C), np.float32)],
                                       [np.zeros((0, C), np.float32)]]
        with torch.inference_mode():
            for i in range(0, len(arr), batch_size):
                t = torch.as_tensor(arr[i:i + batch_size], dtype=torch.float32, device=self.device)
                mu, lk, lw = self.forward_mixture(t)
                for o, x in zip(out, (mu, torch.exp(lk), torch.exp(lw))):
                    o.append(x.float().cpu().numpy())
        mu_all, k_all, w_all = (np.concatenate(o) for o in out)
        return mu_all, k_all, w_all

    def predict(self, poses: np.ndarray, batch_size: int = 16384) -> tuple[np.ndarray, np.ndarray]:
        """``poses [N, 7]`` numpy -> ``(μ float32 [N, d], κ float32 [N])``, batched, without autograd
        (a mixture field: each pose's dominant component)."""
        arr = self._check_predict(poses, batch_size)
        mus = [np.zeros((0, self.cfg.dim), np.float32)]
        kappas = [np.zeros((0,), np.float32)]
        with torch.inference_mode():
            for i in range(0, len(arr), batch_size):
                t = torch.as_tensor(arr[i:i + batch_size], dtype=torch.float32, device=self.device)
                mu, lk = self(t)
                mus.append(mu.float().cpu().numpy())
                kappas.append(torch.exp(lk).float().cpu().numpy())
        return np.concatenate(mus), np.concatenate(kappas)

    @staticmethod
    def _check_predict(poses: np.ndarray, batch_size: int) -> np.ndarray:
        arr = np.asarray(poses, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 7:
            raise QueryError(f"LanguageField.predict: poses must be [N, 7], got {arr.shape}", code="BAD_POSE")
        if not np.isfinite(arr).all():
            bad = int(np.argwhere(~np.isfinite(arr))[0, 0])
            raise QueryError(f"LanguageField.predict: pose row {bad} is not finite", code="BAD_POSE")
        if len(arr) and not (np.linalg.norm(arr[:, 3:], axis=1) > 1e-12).all():
            bad = int(np.argmin(np.linalg.norm(arr[:, 3:], axis=1)))
            raise QueryError(f"LanguageField.predict: pose row {bad} has a zero quaternion", code="BAD_POSE")
        require(isinstance(batch_size, int) and batch_size >= 1, "LanguageField.predict", "batch_size",
                batch_size, "must be an integer >= 1")
        return arr

    def describe(self) -> dict[str, Any]:
        """JSON-able description: ``arch``, every ``FieldConfig`` field, ``pos_offset``, ``pos_scale``
        (a one-component field: without ``components``, as ``/2`` wrote it)."""
        cfg = dataclasses.asdict(self.cfg)
        if self.cfg.components == 1:
            cfg.pop("components")
        return {"arch": FIELD_ARCH if self.cfg.components == 1 else MIXTURE_ARCH, **cfg,
                "pos_offset": [float(x) for x in self.pos_offset.cpu()],
                "pos_scale": [float(x) for x in self.pos_scale.cpu()]}

    @classmethod
    def from_description(cls, desc: dict[str, Any]) -> "LanguageField":
        """A freshly initialised field with the architecture and normalisation of ``desc``."""
        if not isinstance(desc, dict):
            raise BundleError(f"field description must be a dict, got {type(desc).__name__}")
        if desc.get("arch") not in READABLE_ARCHS:
            raise BundleError(f"field description has arch {desc.get('arch')!r}; this lamp reads "
                              f"{list(READABLE_ARCHS)}: rebuild the map with this version of lamp",
                              pointer="arch")
        names = {f.name for f in dataclasses.fields(FieldConfig)}
        if desc.get("arch") != MIXTURE_ARCH:
            names.discard("components")  # one component before /3
        known = names | {"arch", "pos_offset", "pos_scale"}
        unknown = sorted(set(desc) - known)
        if unknown:
            raise BundleError(f"field description has unknown keys {unknown}", pointer=unknown[0])
        missing = [k for k in ("dim", "pos_offset", "pos_scale") if k not in desc]
        if missing:
            raise BundleError(f"field description lacks {missing}", pointer=missing[0])
        cfg = FieldConfig(**{k: desc[k] for k in names if k in desc})
        return cls(cfg, desc["pos_offset"], desc["pos_scale"])


WEIGHT_DTYPES = {"float16": torch.float16, "float32": torch.float32}


def save_field(field: LanguageField, path: str | Path, weights_dtype: str = "float16") -> None:
    """Write the weights and normalisation to ``path`` (safetensors; the description goes in
    the header metadata under ``lamp_field``).

    Learned weights are stored as ``weights_dtype`` (default float16: half the bytes; measured on
    the small site, rounding every weight to float16 changed no success, see
    benchmarks/results/field_encoding.md); the normalisation buffers stay float32 (positions of
    hundreds of metres need it). Loading casts everything back to float32.
    """
    require(weights_dtype in WEIGHT_DTYPES, "save_field", "weights_dtype", weights_dtype,
            f"must be one of {sorted(WEIGHT_DTYPES)}")
    params = {n for n, _ in field.named_parameters()}
    tensors = {k: v.detach().to("cpu", copy=True).to(WEIGHT_DTYPES[weights_dtype] if k in params else v.dtype)
               .contiguous() for k, v in field.state_dict().items()}
    save_file(tensors, str(path), metadata={"arch": field.describe()["arch"], "lamp_field": json.dumps(field.describe()),
                                            "weights_dtype": weights_dtype})


def load_field(path: str | Path, desc: dict[str, Any] | None = None, device: str | torch.device = "cpu"
               ) -> LanguageField:
    """Load a field written by ``save_field``, in eval mode on ``device``.

    ``desc`` is the description recorded beside the weights (``bundle.json``); when None
    the copy in the file's metadata is used. The normalisation stored in the file must
    match ``desc``.
    """
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"field weights not found: {path}")
    try:
        if desc is None:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
            if "lamp_field" not in meta:
                raise BundleError(f"{path}: no field description in the file metadata; pass desc")
            desc = json.loads(meta["lamp_field"])
        state = {k: v.float() for k, v in load_file(str(path), device="cpu").items()}
    except BundleError:
        raise
    except Exception as e:  # safetensors raises its own error types on corrupt files
        raise BundleError(f"{path}: cannot read safetensors file: {e}") from e
    field = LanguageField.from_description(desc)
    try:
        field.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise BundleError(f"{path}: weights do not match the field description: {e}") from e
    for name in ("pos_offset", "pos_scale"):
        want = torch.as_tensor(np.asarray(desc[name], dtype=np.float64), dtype=torch.float32)
        if not torch.allclose(getattr(field, name), want, rtol=1e-6, atol=1e-6):
            raise BundleError(f"{path}: stored {name} {getattr(field, name).tolist()} differs from the "
                              f"description's {want.tolist()}", pointer=name)
    return field.to(device).eval()
