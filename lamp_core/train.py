"""Fitting a ``LanguageField`` to (pose, embedding) pairs by vMF maximum a posteriori.

Objective, per sample ``i`` with unit target ``z_i``::

    o_i  = NLL_vMF(μ_i, κ_i; z_i) − log p(κ_i)          (nats)
    loss = mean_i(o_i) / d

``p`` is the Gamma(α, rate β) prior of ``vmf.gamma_log_prior`` on ``κ/d`` (default),
on ``κ`` (the paper read literally; an ablation — it drags κ far below the data's
concentration at large d) or absent (``"none"``). Dividing by ``d`` keeps the loss
O(1) whatever the encoder, so ``lr`` and ``grad_clip`` mean the same at d = 384 and 512;
it does not move the optimum. Reported NLLs are per sample, in nats, without the prior.

A random ``val_fraction`` of the samples is held out; training stops early when the
held-out NLL has not improved for ``patience`` epochs, and the weights of the best
held-out epoch are restored.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from dataclasses import field as dc_field
from typing import Any, Callable

import numpy as np
import torch

from . import mixture, vmf
from .config import require, require_int
from .errors import CaptureError, ConfigError
from .field import FieldConfig, LanguageField, bounds_normalisation

PRIOR_SCALINGS = ("kappa_over_d", "kappa", "none")
SCHEDULES = ("cosine", "constant")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of ``train_field``."""

    epochs: int = 300
    """Maximum number of passes over the training split."""
    batch_size: int = 1024
    """Samples per Adam step."""
    lr: float = 3e-3
    """Adam learning rate at the start of the schedule."""
    weight_decay: float = 0.0
    """L2 penalty passed to Adam."""
    val_fraction: float = 0.1
    """Share of the samples held out (random split) for early stopping and the report; 0: none."""
    seed: int = 0
    """Seeds the initial weights, the split and the batch order (same seed, same result on one machine)."""
    patience: int | None = 30
    """Stop after this many epochs without a better held-out NLL; None: never stop early."""
    grad_clip: float | None = 1.0
    """Maximum global gradient norm of the (÷d) loss; None: no clipping."""
    prior_alpha: float = 2.0
    """Shape α of the Gamma prior."""
    prior_beta: float = 0.5
    """Rate β of the Gamma prior."""
    prior_scaling: str = "kappa_over_d"
    """Quantity the prior is on: "kappa_over_d" (mode κ = 2d), "kappa" (literal paper, ablation) or "none"."""
    schedule: str = "cosine"
    """Learning-rate schedule over the planned steps: "cosine" (down to lr·lr_min_ratio) or "constant"."""
    lr_min_ratio: float = 0.05
    """Final learning rate of the cosine schedule, as a fraction of ``lr``."""
    rare_view_weight: float = 0.0
    """Extra loss weight of distinctive views: sample ``i`` weighs ``1 + rare_view_weight · r_i / mean(r)``
    with ``r_i = 1 − cos(z_i, mean of its 16 nearest views in position and heading)``. Small objects
    are seen by few poses, and their views differ from their neighbours'; 0 weighs all views alike."""
    hard_view_weight: float = 0.0
    """Hard-view mining: from the second epoch on, the ``hard_view_share`` of the training samples
    with the worst objective when last seen (the previous epoch's batches, so no extra pass) weigh
    ``1 + hard_view_weight`` against 1 for the rest, the weights scaled to mean 1 (the step size keeps
    its meaning). The views the field fits worst are re-weighted each epoch instead of stored.
    0: off (every view alike; the training is then the same, step for step)."""
    hard_view_share: float = 0.1
    """Share of the training samples that count as hard for ``hard_view_weight``."""
    progress: bool = False
    """Show a tqdm progress bar over epochs."""
    device: str = "cpu"
    """Torch device to train on ("cpu", "cuda", "cuda:1", ...)."""
    max_seconds: float | None = None
    """Wall-clock cap on the training loop (checked every step); None: no cap."""

    def __post_init__(self) -> None:
        c = "TrainConfig"

        def is_num(x: Any) -> bool:
            return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

        require_int(self, "epochs", "batch_size")
        require(is_num(self.lr) and self.lr > 0, c, "lr", self.lr, "must be a finite number > 0")
        require(is_num(self.weight_decay) and self.weight_decay >= 0, c, "weight_decay", self.weight_decay,
                "must be a finite number >= 0")
        require(is_num(self.val_fraction) and 0 <= self.val_fraction < 1, c, "val_fraction",
                self.val_fraction, "must be in [0, 1)")
        require_int(self, "seed", lo=0)
        require_int(self, "patience", optional=True)
        require(self.grad_clip is None or (is_num(self.grad_clip) and self.grad_clip > 0), c, "grad_clip",
                self.grad_clip, "must be None or a finite number > 0")
        require(is_num(self.prior_alpha) and self.prior_alpha > 0, c, "prior_alpha", self.prior_alpha,
                "must be a finite number > 0")
        require(is_num(self.prior_beta) and self.prior_beta > 0, c, "prior_beta", self.prior_beta,
                "must be a finite number > 0")
        require(self.prior_scaling in PRIOR_SCALINGS, c, "prior_scaling", self.prior_scaling,
                f"must be one of {PRIOR_SCALINGS}")
        require(self.schedule in SCHEDULES, c, "schedule", self.schedule, f"must be one of {SCHEDULES}")
        require(is_num(self.lr_min_ratio) and 0 <= self.lr_min_ratio <= 1, c, "lr_min_ratio",
                self.lr_min_ratio, "must be in [0, 1]")
        require(is_num(self.rare_view_weight) and self.rare_view_weight >= 0, c, "rare_view_weight",
                self.rare_view_weight, "must be a finite number >= 0")
        require(is_num(self.hard_view_weight) and self.hard_view_weight >= 0, c, "hard_view_weight",
                self.hard_view_weight, "must be a finite number >= 0")
        require(is_num(self.hard_view_share) and 0 < self.hard_view_share < 1, c, "hard_view_share",
                self.hard_view_share, "must be in (0, 1)")
        require(isinstance(self.progress, bool), c, "progress", self.progress, "must be a bool")
        require(isinstance(self.device, str) and self.device != "", c, "device", self.device,
                "must be a torch device string such as 'cpu' or 'cuda'")
        require(self.max_seconds is None or (is_num(self.max_seconds) and self.max_seconds > 0), c,
                "max_seconds", self.max_seconds, "must be None or a finite number > 0")


TRAIN_PRESETS: dict[str, TrainConfig] = {
    "tiny": TrainConfig(epochs=40, batch_size=256, lr=5e-3, patience=10),
    "small": TrainConfig(epochs=150, batch_size=512, lr=3e-3, patience=20),
    "default": TrainConfig(epochs=300, batch_size=1024, lr=3e-3, patience=30),
}
"""Named training settings: ``tiny`` (a few seconds on a few thousand samples, for tests),
``small`` and ``default``. All are bounded by epochs, not time, so a result does not
depend on machine load; set ``max_seconds`` for a hard wall-clock cap."""


@dataclass
class TrainReport:
    """What ``train_field`` did. NLLs are per-sample means in nats without the prior."""

    epochs_run: int
    """Epochs started (the last may be partial when ``max_seconds`` hit)."""
    seconds: float
    """Wall-clock time of the whole call."""
    n_train: int
    n_val: int
    train_nll: float
    """Training-split NLL of the returned weights."""
    val_nll: float | None
    """Held-out NLL of the returned weights (None without a held-out split)."""
    val_mean_cos: float | None
    """Mean cosine between μ and the held-out embeddings."""
    val_median_kappa: float | None
    """Median κ over the held-out poses."""
    best_epoch: int
    """Epoch (1-based) whose weights were returned."""
    stopped_early: bool
    """True when ``patience`` ran out."""
    stop_reason: str
    """"patience", "max_seconds" or "epochs"."""
    prior_scaling: str
    val_nll_curve: list[float] = dc_field(default_factory=list)
    """Held-out NLL after each epoch (empty without a held-out split)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-able copy (plain floats and ints)."""
        out = {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in asdict(self).items()}
        out["val_nll_curve"] = [float(x) for x in self.val_nll_curve]
        return out


def _check_inputs(poses: np.ndarray, embeddings: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    poses = np.asarray(poses)
    embeddings = np.asarray(embeddings)
    if poses.ndim != 2 or poses.shape[1] != 7:
        raise CaptureError(f"poses must be [N, 7] (tx, ty, tz, qx, qy, qz, qw), got shape {poses.shape}")
    if embeddings.ndim != 2:
        raise CaptureError(f"embeddings must be [N, d], got shape {embeddings.shape}")
    if len(poses) != len(embeddings):
        raise CaptureError(f"row-count mismatch: {len(poses)} poses but {len(embeddings)} embeddings")
    if len(poses) == 0:
        raise CaptureError("no training samples (0 poses)")
    if embeddings.shape[1] != dim:
        raise CaptureError(f"embeddings have dimension {embeddings.shape[1]} but field_cfg.dim = {dim}")
    poses = poses.astype(np.float64)
    embeddings = embeddings.astype(np.float32)
    for name, arr in (("poses", poses), ("embeddings", embeddings)):
        bad = ~np.isfinite(arr)
        if bad.any():
            r, col = (int(i) for i in np.argwhere(bad)[0])
            raise CaptureError(f"{name} value {arr[r, col]} is not finite", row=r, column=f"{name}[{col}]")
    qn = np.linalg.norm(poses[:, 3:], axis=1)
    if (qn < 1e-8).any():
        raise CaptureError("zero quaternion", row=int(np.argmin(qn)), column="qx..qw")
    en = np.linalg.norm(embeddings, axis=1)
    if (en < 1e-12).any():
        raise CaptureError("zero embedding cannot be normalised", row=int(np.argmin(en)), column="embeddings")
    return poses, embeddings / en[:, None]


def rare_view_weights(poses: np.ndarray, z: np.ndarray, strength: float, k: int = 16) -> np.ndarray:
    """Per-sample loss weights ``[N]`` (mean 1 + strength) favouring views unlike their neighbours'.

    Neighbours: the ``k`` nearest poses in (x, y, 3 m · cos yaw, 3 m · sin yaw) of the optical axis,
    so views from one spot in other directions are not neighbours.
    """
    from scipy.spatial import cKDTree

    from .geometry import quat_to_matrix

    fwd = quat_to_matrix(poses[:, 3:])[:, :, 2]  # optical axis in the world
    yaw = np.arctan2(fwd[:, 1], fwd[:, 0])
    key = np.stack([poses[:, 0], poses[:, 1], 3 * np.cos(yaw), 3 * np.sin(yaw)], 1)
    k = int(min(k, len(poses)))
    _, nn = cKDTree(key).query(key, k=k)
    nn = np.asarray(nn).reshape(len(poses), k)
    local = z[nn].mean(1)
    local /= np.maximum(np.linalg.norm(local, axis=1, keepdims=True), 1e-12)
    r = np.clip(1.0 - (z * local).sum(1), 0.0, None)
    return (1.0 + strength * r / max(float(r.mean()), 1e-12)).astype(np.float32)


def hard_view_weights(last: torch.Tensor, share: float, weight: float) -> torch.Tensor:
    """Loss weights ``[N]`` of hard-view mining: the ``share`` of samples of highest ``last``
    objective weigh ``1 + weight``, the rest 1, scaled to mean 1 (ties at the cut: lowest index)."""
    n = len(last)
    k = int(min(max(round(share * n), 1), n))
    w = torch.ones(n, dtype=torch.float32, device=last.device)
    w[torch.topk(last, k, sorted=False).indices] = 1.0 + weight
    return w / w.mean()


def _objective(field: LanguageField, poses: torch.Tensor, z: torch.Tensor, cfg: TrainConfig,
               weights: torch.Tensor | None = None, record: torch.Tensor | None = None,
               idx: torch.Tensor | None = None) -> torch.Tensor:
    """Scalar loss ``mean(w · (NLL − log prior)) / d`` of one batch (see the module docstring);
    a mixture field: the mixture NLL, the prior on every component's κ. With ``record``, each
    sample's objective (before the weights) is written to ``record[idx]`` (hard-view mining)."""
    if field.cfg.components > 1:
        mu, log_kappa, log_w = field.forward_mixture(poses)  # [B, C, d], [B, C], [B, C]
        obj = mixture.mixture_nll(mu, torch.exp(log_kappa), log_w, z, normalize=False)  # [B]
    else:
        mu, log_kappa = field(poses)  # [B, d], [B]
        obj = vmf.nll(mu, torch.exp(log_kappa), z, normalize=False)  # [B]
    if cfg.prior_scaling != "none":
        prior = vmf.gamma_log_prior(log_kappa, field.cfg.dim, cfg.prior_alpha, cfg.prior_beta, cfg.prior_scaling)
        obj = obj - (prior.sum(1) if prior.ndim == 2 else prior)
    if record is not None:
        record[idx] = obj.detach()
    if weights is not None:
        obj = obj * weights
    return obj.mean() / field.cfg.dim


@torch.no_grad()
def _evaluate(field: LanguageField, poses: torch.Tensor, z: torch.Tensor, batch: int = 16384
              ) -> tuple[float, float, float]:
    """``(mean NLL, mean cos(μ, z), median κ)`` over all rows (a mixture field: its NLL, the best
    component's cosine, the dominant component's κ)."""
    nlls, coss, kappas = [], [], []
    for i in range(0, len(poses), batch):
        zb = z[i:i + batch]
        if field.cfg.components > 1:
            mu, lk, lw = field.forward_mixture(poses[i:i + batch])
            nlls.append(mixture.mixture_nll(mu, torch.exp(lk), lw, zb, normalize=False))
            coss.append((mu * zb[:, None, :]).sum(-1).max(1).values)
            kappas.append(torch.exp(lk.gather(1, lw.argmax(1, keepdim=True))[:, 0]))
            continue
        mu, lk = field(poses[i:i + batch])
        k = torch.exp(lk)
        nlls.append(vmf.nll(mu, k, zb, normalize=False))
        coss.append((mu * zb).sum(-1))
        kappas.append(k)
    return (float(torch.cat(nlls).mean()), float(torch.cat(coss).mean()), float(torch.cat(kappas).median()))


def train_field(poses: np.ndarray, embeddings: np.ndarray, field_cfg: FieldConfig, train_cfg: TrainConfig,
                *, pos_offset: np.ndarray | None = None, pos_scale: np.ndarray | None = None,
                on_epoch: Callable[[int, int], None] | None = None) -> tuple[LanguageField, TrainReport]:
    """Fit a field to ``poses [N, 7]`` (T_world_camera, xyzw) and ``embeddings [N, d]``.

    Embeddings are L2-normalised here. ``pos_offset``/``pos_scale`` default to
    ``bounds_normalisation`` of all positions. Returns the best-held-out-NLL weights in
    eval mode on ``train_cfg.device``, and a ``TrainReport``. Bad input (shape or row
    mismatch, NaN/inf, zero quaternion or embedding, wrong dimension) raises
    ``CaptureError`` naming it.
    """
    t0 = time.perf_counter()
    if not isinstance(field_cfg, FieldConfig):
        raise TypeError(f"field_cfg must be a FieldConfig, got {type(field_cfg).__name__}")
    if not isinstance(train_cfg, TrainConfig):
        raise TypeError(f"train_cfg must be a TrainConfig, got {type(train_cfg).__name__}")
    poses, z_np = _check_inputs(poses, embeddings, field_cfg.dim)
    n = len(poses)
    if pos_offset is None or pos_scale is None:
        off, sc = bounds_normalisation(poses[:, :3])
        pos_offset = off if pos_offset is None else pos_offset
        pos_scale = sc if pos_scale is None else pos_scale
    try:
        device = torch.device(train_cfg.device)
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError) as e:
        raise ConfigError(f"TrainConfig.device = {train_cfg.device!r} is not available here ({e}); "
                          "use device='cpu'", pointer="device") from e

    rng = np.random.default_rng(train_cfg.seed)
    n_val = int(round(train_cfg.val_fraction * n)) if n >= 2 else 0
    n_val = min(max(n_val, 1 if train_cfg.val_fraction > 0 and n >= 2 else 0), n - 1)
    perm = rng.permutation(n)
    val_idx, tr_idx = np.sort(perm[:n_val]), np.sort(perm[n_val:])

    torch.manual_seed(train_cfg.seed)
    field = LanguageField(field_cfg, pos_offset, pos_scale).to(device)
    gen = torch.Generator().manual_seed(train_cfg.seed)

    P = torch.as_tensor(poses, dtype=torch.float32, device=device)  # [N, 7]
    Z = torch.as_tensor(z_np, dtype=torch.float32, device=device)  # [N, d]
    P_tr, Z_tr = P[tr_idx], Z[tr_idx]
    W_tr = None
    if train_cfg.rare_view_weight > 0:
        W_tr = torch.as_tensor(rare_view_weights(poses, z_np, train_cfg.rare_view_weight)[tr_idx], device=device)
    P_val, Z_val = P[val_idx], Z[val_idx]
    n_tr = len(tr_idx)
    mining = train_cfg.hard_view_weight > 0
    last_obj = torch.zeros(n_tr, dtype=torch.float32, device=device) if mining else None  # hard-view mining

    opt = torch.optim.Adam(field.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    steps_per_epoch = math.ceil(n_tr / train_cfg.batch_size)
    total_steps = max(1, steps_per_epoch * train_cfg.epochs)
    if train_cfg.schedule == "cosine":
        r = train_cfg.lr_min_ratio
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda k: r + (1 - r) * 0.5 * (1 + math.cos(math.pi * min(k, total_steps) / total_steps)))
    else:
        sched = None

    bar = None
    if train_cfg.progress:
        from tqdm import tqdm
        bar = tqdm(total=train_cfg.epochs, desc="train field", unit="epoch")

    best_val, best_epoch, best_state = math.inf, 0, None
    since_best, epochs_run, stop_reason = 0, 0, "epochs"
    curve: list[float] = []
    deadline = None if train_cfg.max_seconds is None else t0 + train_cfg.max_seconds
    for epoch in range(1, train_cfg.epochs + 1):
        field.train()
        epochs_run = epoch
        order = torch.randperm(n_tr, generator=gen).to(device)
        timed_out = False
        W_ep = W_tr
        if mining and epoch > 1:
            hw = hard_view_weights(last_obj, train_cfg.hard_view_share, train_cfg.hard_view_weight)
            W_ep = hw if W_tr is None else W_tr * hw
        for s in range(steps_per_epoch):
            idx = order[s * train_cfg.batch_size:(s + 1) * train_cfg.batch_size]
            loss = _objective(field, P_tr[idx], Z_tr[idx], train_cfg, None if W_ep is None else W_ep[idx],
                              record=last_obj, idx=idx)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if train_cfg.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(field.parameters(), train_cfg.grad_clip)
            opt.step()
            if sched is not None:
                sched.step()
            if deadline is not None and time.perf_counter() > deadline:
                timed_out = True
                break
        field.eval()
        if n_val > 0:
            val_nll, val_cos, _ = _evaluate(field, P_val, Z_val)
            if not math.isfinite(val_nll):
                raise FloatingPointError(f"held-out NLL became {val_nll} at epoch {epoch}; lower TrainConfig.lr")
            curve.append(val_nll)
            if val_nll < best_val:
                best_val, best_epoch, since_best = val_nll, epoch, 0
                best_state = {k: v.detach().clone() for k, v in field.state_dict().items()}
            else:
                since_best += 1
            if bar is not None:
                bar.set_postfix(val_nll=f"{val_nll:.1f}", val_cos=f"{val_cos:.3f}")
        else:
            best_epoch = epoch
        if bar is not None:
            bar.update(1)
        if on_epoch is not None:
            on_epoch(epoch, train_cfg.epochs)  # (epochs done, epochs planned)
        if timed_out:
            stop_reason = "max_seconds"
            break
        if n_val > 0 and train_cfg.patience is not None and since_best >= train_cfg.patience:
            stop_reason = "patience"
            break
    if bar is not None:
        bar.close()

    if best_state is not None:
        field.load_state_dict(best_state)
    field.eval()
    train_nll, _, _ = _evaluate(field, P_tr, Z_tr)
    if n_val > 0:
        val_nll, val_cos, val_kappa = _evaluate(field, P_val, Z_val)
    else:
        val_nll = val_cos = val_kappa = None
    report = TrainReport(epochs_run=epochs_run, seconds=time.perf_counter() - t0, n_train=n_tr, n_val=n_val,
                         train_nll=train_nll, val_nll=val_nll, val_mean_cos=val_cos, val_median_kappa=val_kappa,
                         best_epoch=best_epoch, stopped_early=stop_reason == "patience", stop_reason=stop_reason,
                         prior_scaling=train_cfg.prior_scaling, val_nll_curve=curve)
    return field, report
