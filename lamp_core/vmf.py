"""von Mises–Fisher numerics for the language field (pure torch, differentiable).

The field outputs a vMF distribution on the unit sphere in R^d: mean direction ``μ``
(unit) and concentration ``κ ≥ 0``, density ``C_d(κ)·exp(κ μᵀz)`` with
``C_d(κ) = κ^v / ((2π)^(d/2) I_v(κ))`` and ``v = d/2 − 1``.

Everything here uses one smooth formula for all κ — the uniform asymptotic (Debye)
expansion of ``I_v`` to order U4 (DLMF 10.41.3, 10.41.10). With ``s = sqrt(v² + κ²)``
and ``p = v/s``::

    log I_v(κ) ≈ s + v·log(κ/(v+s)) − ½·log(2π) − ½·log s + log S(p)
    S(p)       = 1 + Σ_{k=1..4} U_k(p) / v^k

There is no threshold and no piecewise branch, so the derivative in κ is continuous
(a branch pins the learned κ at the threshold). The expansion is accurate only for a
large order: every function here rejects ``d < 32`` (``v < 15``) with ``ConfigError``.
Accuracy against mpmath for v = 191 and 255 over κ ∈ [1e-6, 1e7]: relative error
≤ 4e-14 in float64; in float32 the error is ≤ ~4e-7 of ``max(|value|, v + κ)`` (the size
of the terms that cancel — so relative error is larger where ``log I_v`` crosses 0).
At d = 32 (v = 15) the float64 absolute error of ``log I_v`` is below 3e-8.

Work in float32 or float64 (fp16 cannot hold κ > 65504). All functions run on
whatever device their inputs are on.
"""

from __future__ import annotations

import functools
import math
import numbers

import torch
import torch.nn.functional as F

from .config import require

MIN_DIM = 32
"""Smallest embedding dimension the expansion is accurate for (order v = d/2 − 1 ≥ 15)."""

PRIOR_SCALINGS = ("kappa_over_d", "kappa")
"""Quantities the Gamma prior may be placed on (see ``gamma_log_prior``)."""

_LOG_2PI = math.log(2.0 * math.pi)

# Debye polynomials U_k(p) as {power of p: coefficient} (DLMF 10.41.10).
_U = (
    {1: 3.0 / 24, 3: -5.0 / 24},
    {2: 81.0 / 1152, 4: -462.0 / 1152, 6: 385.0 / 1152},
    {3: 30375.0 / 414720, 5: -369603.0 / 414720, 7: 765765.0 / 414720, 9: -425425.0 / 414720},
    {4: 4465125.0 / 39813120, 6: -94121676.0 / 39813120, 8: 349922430.0 / 39813120,
     10: -446185740.0 / 39813120, 12: 185910725.0 / 39813120},
)


@functools.lru_cache(maxsize=64)
def _series_coeffs(v: float) -> tuple[float, ...]:
    """Coefficients c_n (n = 0..12) of ``S(p) − 1 = Σ_n c_n p^n`` for order ``v``."""
    c = [0.0] * 13
    for k, poly in enumerate(_U, start=1):
        for n, a in poly.items():
            c[n] += a / v ** k
    return tuple(c)


def _horner(coeffs: tuple[float, ...], p: torch.Tensor) -> torch.Tensor:
    """``Σ_n coeffs[n]·p^n`` by Horner's rule (``coeffs`` are Python floats)."""
    out = torch.full_like(p, coeffs[-1])
    for a in reversed(coeffs[:-1]):
        out = out * p + a
    return out


def _check_order(v: float, what: str) -> None:
    require(isinstance(v, (int, float)) and math.isfinite(v) and v >= MIN_DIM / 2 - 1,
            "vmf", what, v,
            f"the Debye expansion needs order v >= {MIN_DIM / 2 - 1:g} (dimension d >= {MIN_DIM}); "
            "it is badly off for small orders")


def _check_dim(d: int) -> float:
    require(isinstance(d, numbers.Integral) and not isinstance(d, bool) and d >= MIN_DIM, "vmf", "d", d,
            f"must be an integer >= {MIN_DIM} (the Debye expansion is inaccurate below that)")
    return int(d) / 2.0 - 1.0


def _as_float_tensor(x: torch.Tensor | float) -> torch.Tensor:
    x = torch.as_tensor(x)
    if not torch.is_floating_point(x):
        x = x.to(torch.get_default_dtype())
    return x


def _s_p_eps(v: float, kappa: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``s = sqrt(v²+κ²)`` [...], ``p = v/s`` [...], ``ε = S(p) − 1`` [...]."""
    s = torch.sqrt(v * v + kappa * kappa)
    p = v / s
    eps = _horner(_series_coeffs(v), p)
    return s, p, eps


def log_bessel_iv(v: float, kappa: torch.Tensor | float) -> torch.Tensor:
    """``log I_v(κ)`` for order ``v ≥ 15`` and ``κ ≥ 0`` (``−inf`` at κ = 0).

    ``kappa``: tensor of any shape; the result has the same shape, dtype and device.
    """
    _check_order(v, "v")
    v = float(v)
    kappa = _as_float_tensor(kappa)
    s, _, eps = _s_p_eps(v, kappa)
    return (s + v * (torch.log(kappa) - torch.log(v + s))
            - 0.5 * _LOG_2PI - 0.5 * torch.log(s) + torch.log1p(eps))


def log_normalizer(kappa: torch.Tensor | float, d: int) -> torch.Tensor:
    """``log C_d(κ)`` [same shape as ``kappa``]; finite and smooth at κ = 0.

    The ``log κ`` terms of ``κ^v`` and ``I_v`` cancel analytically::

        log C_d(κ) = −s + v·log(v+s) + ½·log s − log S(p) − ((d−1)/2)·log(2π)

    Its derivative in κ is ``−A_d(κ)`` (see ``mean_cosine``), 0 at κ = 0.
    """
    v = _check_dim(d)
    kappa = _as_float_tensor(kappa)
    s, _, eps = _s_p_eps(v, kappa)
    return -s + v * torch.log(v + s) + 0.5 * torch.log(s) - torch.log1p(eps) - 0.5 * (d - 1) * _LOG_2PI


def nll(mu: torch.Tensor, kappa: torch.Tensor, z: torch.Tensor, *, normalize: bool = True) -> torch.Tensor:
    """Per-sample vMF negative log-likelihood ``−log C_d(κ) − κ μᵀz``.

    Args:
        mu: ``[N, d]`` mean directions.
        kappa: ``[N]`` concentrations (≥ 0).
        z: ``[N, d]`` observed embeddings.
        normalize: L2-normalise ``mu`` and ``z`` here (default). Pass ``False`` only
            when both are already unit vectors (the result is then wrong otherwise).

    Returns:
        ``[N]`` NLL in nats. Computed in the float32-safe form (``1 − μᵀz = ½‖μ − z‖²``,
        ``s − κ = v²/(s+κ)``)::

            NLL = v²/(s+κ) + κ·½‖μ − z‖² − v·log(v+s) − ½·log s + log S(p) + ((d−1)/2)·log(2π)
    """
    if mu.ndim != 2 or z.shape != mu.shape or kappa.shape != mu.shape[:1]:
        raise ValueError(f"vmf.nll: expected mu [N, d], kappa [N], z [N, d]; got mu {tuple(mu.shape)}, "
                         f"kappa {tuple(kappa.shape)}, z {tuple(z.shape)}")
    d = int(mu.shape[-1])
    v = _check_dim(d)
    if normalize:
        mu = F.normalize(mu, dim=-1)
        z = F.normalize(z, dim=-1)
    s, _, eps = _s_p_eps(v, kappa)
    half_sq = 0.5 * (mu - z).pow(2).sum(-1)  # [N] = 1 − μᵀz
    return (v * v / (s + kappa) + kappa * half_sq - v * torch.log(v + s) - 0.5 * torch.log(s)
            + torch.log1p(eps) + 0.5 * (d - 1) * _LOG_2PI)


def mean_cosine(kappa: torch.Tensor | float, d: int) -> torch.Tensor:
    """Mean resultant length ``A_d(κ) = I_{d/2}(κ)/I_{d/2−1}(κ) = E[μᵀz]`` [same shape as ``kappa``].

    Closed form of ``−∂ log C_d/∂κ``: ``κ/(v+s) − κ/(2s²) − (vκ/s³)·S'(p)/S(p)``.
    ``A → κ/d`` as κ → 0 and ``1 − A → (d−1)/(2κ)`` for large κ. Useful as a confidence
    score in [0, 1).
    """
    v = _check_dim(d)
    kappa = _as_float_tensor(kappa)
    c = _series_coeffs(v)
    s, p, eps = _s_p_eps(v, kappa)
    dc = tuple(n * c[n] for n in range(1, len(c)))  # coefficients of S'(p)
    ds = _horner(dc, p)
    return kappa / (v + s) - kappa / (2.0 * s * s) - (v * kappa / s ** 3) * ds / (1.0 + eps)


def gamma_log_prior(log_kappa: torch.Tensor, d: int, alpha: float = 2.0, beta: float = 0.5,
                    scaling: str = "kappa_over_d") -> torch.Tensor:
    """Gamma(α, rate β) log-density of ``x``, with ``x = κ/d`` or ``x = κ``, from ``ℓ = log κ``.

    Args:
        log_kappa: ``[...]`` ℓ = log κ (the field's bounded output). The prior is computed
            from ℓ directly (``log x = ℓ − log d`` or ``ℓ``, ``x = exp(log x)``), never as
            ``log`` of a clamped κ, so it is finite and smooth for every ℓ.
        d: embedding dimension (≥ 32).
        alpha, beta: shape and **rate** (mode ``(α−1)/β``; α=2, β=0.5 gives mode x = 2).
        scaling: ``"kappa_over_d"`` (default; mode κ = 2d, which keeps κ from diverging
            without flattening it) or ``"kappa"`` (the paper read literally: mode κ = 2,
            which at d = 512 drags κ towards a near-uniform distribution — an ablation).

    Returns:
        ``[...]`` exactly ``torch.distributions.Gamma(α, β).log_prob(x)``::

            α·log β − lgamma(α) + (α−1)·log x − β·x

        It is a density in ``x``. For ``"kappa_over_d"`` the density of κ differs by the
        constant ``−log d``; no Jacobian to ℓ is added (the prior is a MAP penalty on κ,
        as in the paper). Neither changes the optimum's dependence on the data.
    """
    _check_dim(d)
    require(isinstance(alpha, (int, float)) and math.isfinite(alpha) and alpha > 0,
            "vmf", "alpha", alpha, "must be a finite number > 0")
    require(isinstance(beta, (int, float)) and math.isfinite(beta) and beta > 0,
            "vmf", "beta", beta, "must be a finite number > 0")
    require(scaling in PRIOR_SCALINGS, "vmf", "scaling", scaling, f"must be one of {PRIOR_SCALINGS}")
    log_kappa = _as_float_tensor(log_kappa)
    log_x = log_kappa - math.log(d) if scaling == "kappa_over_d" else log_kappa
    return (alpha * math.log(beta) - math.lgamma(alpha)) + (alpha - 1.0) * log_x - beta * torch.exp(log_x)
