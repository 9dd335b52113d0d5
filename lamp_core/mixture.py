"""A mixture of von Mises–Fisher distributions as the field's output (``FieldConfig.components > 1``).

A camera sees several things at once, and poses a few metres apart see different ones: one mean
direction per pose averages a small object's views into its surroundings. A mixture head gives
each pose ``C`` unit directions ``μ_c`` with concentrations ``κ_c`` and weights ``w_c`` (softmax),
trained on the mixture likelihood::

    −log p(z) = −logsumexp_c( log w_c − NLL_vMF(μ_c, κ_c; z) )

where ``NLL_vMF`` is :func:`lamp_core.vmf.nll`'s float32-safe per-component form (the Debye
normaliser; docs-vmf.md), so the mixture inherits its accuracy and smoothness in κ. A query scores
a pose by its best component (:func:`best_component_scores`); components whose weight is below
``min_weight`` are replaced by the pose's dominant one before scoring (:func:`scoring_directions`),
so a component the field never uses cannot match a goal by chance.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from . import vmf

SCORE_MIN_WEIGHT = 1.0
"""Components below this weight do not score a pose (see :func:`scoring_directions`); 1.0 (default):
the dominant component alone, and the planner keeps no per-component caches. Measured on campus seed 0
(tuning; benchmarks/results/field_mixture_campus_seed0.md), two components, field only: every
component scoring (0.0) SR easy / hard 45.0% / 40.0%, a 0.06 handicap on the minor one 77.5% / 45.0%,
the dominant alone 77.5% / 47.5% (one-component field: 67.5% / 32.5%): the minor components (weight
~0.003) win large objects' queries in the wrong places, while the mixture likelihood keeps the
dominant direction from being dragged by the views it cannot fit."""


def component_nll(mu: torch.Tensor, kappa: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Per-component vMF NLL ``[N, C]`` of unit ``z [N, d]`` under unit ``mu [N, C, d]``, ``kappa [N, C]``."""
    if mu.ndim != 3 or kappa.shape != mu.shape[:2] or z.ndim != 2 or z.shape[0] != mu.shape[0] \
            or z.shape[1] != mu.shape[2]:
        raise ValueError(f"mixture: expected mu [N, C, d], kappa [N, C], z [N, d]; got mu {tuple(mu.shape)}, "
                         f"kappa {tuple(kappa.shape)}, z {tuple(z.shape)}")
    n, c, d = mu.shape
    zz = z[:, None, :].expand(n, c, d).reshape(n * c, d)
    return vmf.nll(mu.reshape(n * c, d), kappa.reshape(n * c), zz, normalize=False).reshape(n, c)


def mixture_nll(mu: torch.Tensor, kappa: torch.Tensor, log_w: torch.Tensor, z: torch.Tensor,
                *, normalize: bool = True) -> torch.Tensor:
    """Negative log-likelihood ``[N]`` (nats) of ``z [N, d]`` under the vMF mixture of each row.

    Args:
        mu: ``[N, C, d]`` component mean directions.
        kappa: ``[N, C]`` concentrations (≥ 0).
        log_w: ``[N, C]`` log weights (each row's ``exp`` sums to 1, e.g. ``log_softmax``).
        z: ``[N, d]`` observed embeddings.
        normalize: L2-normalise ``mu`` and ``z`` first (default).
    """
    if normalize:
        mu = F.normalize(mu, dim=-1)
        z = F.normalize(z, dim=-1)
    if log_w.shape != kappa.shape:
        raise ValueError(f"mixture: log_w {tuple(log_w.shape)} must have kappa's shape {tuple(kappa.shape)}")
    return -torch.logsumexp(log_w - component_nll(mu, kappa, z), dim=1)


def responsibilities(mu: torch.Tensor, kappa: torch.Tensor, log_w: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Posterior ``[N, C]`` of each component having produced unit ``z`` (rows sum to 1)."""
    return torch.softmax(log_w - component_nll(mu, kappa, z), dim=1)


def scoring_directions(mu: np.ndarray, w: np.ndarray, min_weight: float) -> np.ndarray:
    """``mu [..., C, d]`` with every component of weight ``w [..., C]`` below ``min_weight`` replaced
    by its row's dominant (highest-weight) component, so that the best-component score of a row
    only ever comes from a component the field uses. The dominant component is always kept."""
    mu = np.asarray(mu, dtype=np.float32)
    w = np.asarray(w)
    dom = np.take_along_axis(mu, w.argmax(-1)[..., None, None], axis=-2)  # [..., 1, d]
    keep = (w >= min_weight)[..., None]
    return np.where(keep, mu, dom).astype(np.float32)


def best_component_scores(mix: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """Best-component cosine ``[..., B]`` of ``mix [..., C, d]`` to unit goals ``Z [d, B]`` (``[d]``: ``[...]``)."""
    flat = mix.reshape(-1, mix.shape[-1]) @ Z  # [(...)·C, B] or [(...)·C]
    return flat.reshape(*mix.shape[:-1], *Z.shape[1:]).max(axis=mix.ndim - 2)


def best_component_torch(field, poses: "torch.Tensor", Z: "torch.Tensor") -> tuple["torch.Tensor", "torch.Tensor"]:
    """Differentiable best-component cosine ``[N]`` of the field at ``poses [N, 7]`` to unit goals
    ``Z [N, d]`` (row by row) and the log κ ``[N]`` of that component (the fine stage of a mixture field)."""
    mu, log_kappa, _ = field.forward_mixture(poses)  # [N, C, d], [N, C]
    sim, best = (mu * Z[:, None, :]).sum(-1).max(1)  # [N]
    return sim, log_kappa.gather(1, best[:, None])[:, 0]
