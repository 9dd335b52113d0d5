"""vMF numerics against mpmath reference values, scipy, autograd and closed forms."""

from __future__ import annotations

import math

import mpmath
import numpy as np
import pytest
import torch
from scipy.optimize import brentq
from scipy.special import ive
from scipy.stats import vonmises_fisher

from lamp_core import vmf
from lamp_core.errors import ConfigError

F64 = torch.float64


def t64(x):
    return torch.tensor(x, dtype=F64)


# ---------------------------------------------------------------- reference values (docs-vmf.md, mpmath)

@pytest.mark.parametrize("v,kappa,ref", [
    (255, 1e-3, -3099.9422283006551),
    (255, 1.0, -1338.4636556005421),
    (255, 255.0, 132.01139402314632),
    (255, 1e4, 9991.2246673969155),
    (255, 1e5, 99992.999473534856),
    (191, 1.0, -948.11954571191863),
    (191, 1e3, 977.43269706441326),
])
def test_log_bessel_reference_values(v, kappa, ref):
    got = float(vmf.log_bessel_iv(v, t64(kappa)))
    assert got == pytest.approx(ref, rel=1e-13, abs=0)
    got32 = float(vmf.log_bessel_iv(v, torch.tensor(kappa, dtype=torch.float32)))
    assert got32 == pytest.approx(ref, rel=1e-6)


@pytest.mark.parametrize("v", [15, 31])
def test_log_bessel_small_orders_against_mpmath(v):
    # d = 32 and 64: the expansion is least accurate at its smallest allowed order.
    mpmath.mp.dps = 30
    for kappa in (1e-3, 1.0, 10.0, 15.0, 100.0, 1e4):
        ref = float(mpmath.log(mpmath.besseli(v, kappa)))
        got = float(vmf.log_bessel_iv(v, t64(kappa)))
        assert abs(got - ref) < 1e-7, (v, kappa, got, ref)


@pytest.mark.parametrize("kappa,ref", [
    (1e-3, 1.95312499999258e-6),
    (100.0, 0.188404764014836),
    (1000.0, 0.776530932902539),
    (1e5, 0.997448251264727),
])
def test_mean_cosine_reference_values(kappa, ref):
    assert float(vmf.mean_cosine(t64(kappa), 512)) == pytest.approx(ref, rel=1e-12)


def test_log_normalizer_at_zero():
    k = t64([0.0]).requires_grad_(True)
    logc = vmf.log_normalizer(k, 512)
    expected = math.lgamma(256) - math.log(2) - 256 * math.log(math.pi)
    assert expected == pytest.approx(867.968103160394, abs=1e-9)
    assert float(logc.detach()) == pytest.approx(expected, abs=1e-9)
    (g,) = torch.autograd.grad(logc.sum(), k)
    assert float(g) == 0.0


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("d", [32, 384, 512])
def test_no_nan_at_zero_and_tiny_kappa(dtype, d):
    k = torch.tensor([0.0, 1e-30], dtype=dtype, requires_grad=True)
    mu = torch.nn.functional.normalize(torch.randn(2, d, dtype=dtype), dim=-1)
    z = torch.nn.functional.normalize(torch.randn(2, d, dtype=dtype), dim=-1)
    outs = [vmf.log_normalizer(k, d), vmf.nll(mu, k, z), vmf.mean_cosine(k, d)]
    for o in outs:
        assert torch.isfinite(o).all()
        (g,) = torch.autograd.grad(o.sum(), k)
        assert torch.isfinite(g).all()
    # At κ = 0 the density is uniform: NLL = log area of the sphere, whatever μ and z.
    assert float(outs[1][0].detach()) == pytest.approx(-float(outs[0][0].detach()), rel=1e-6)
    assert float(outs[2][0].detach()) == 0.0


# ---------------------------------------------------------------- derivatives

def test_mean_cosine_equals_minus_dlogC_and_limits():
    k = torch.logspace(-6, 7, 300, dtype=F64).requires_grad_(True)
    for d in (32, 384, 512):
        (g,) = torch.autograd.grad(vmf.log_normalizer(k, d).sum(), k)
        a = vmf.mean_cosine(k.detach(), d)
        assert torch.allclose(-g, a, rtol=1e-12, atol=1e-15)
        # ∂ log C / ∂κ ∈ (−1, 0) for κ > 0, and A_d strictly increasing (no branch, no kink).
        assert bool((g < 0).all() and (g > -1).all())
        assert bool((a[1:] > a[:-1]).all())
        assert float(a[0]) == pytest.approx(1e-6 / d, rel=1e-4)  # A → κ/d
        assert float(1 - a[-1]) == pytest.approx((d - 1) / (2 * 1e7), rel=1e-4)  # 1 − A → (d−1)/(2κ)


def test_gradcheck_and_gradgradcheck_float64():
    torch.manual_seed(0)
    k = t64([0.0, 0.3, 5.0, 40.0, 300.0, 2e3, 1e5]).requires_grad_(True)
    kpos = t64([0.3, 5.0, 300.0, 1e5]).requires_grad_(True)
    d = 32
    mu = torch.randn(4, d, dtype=F64, requires_grad=True)
    z = torch.randn(4, d, dtype=F64, requires_grad=True)
    k4 = t64([0.0, 5.0, 300.0, 1e5]).requires_grad_(True)
    ell = t64([-3.0, 0.0, 4.0, 9.0]).requires_grad_(True)
    cases = [
        (lambda x: vmf.log_normalizer(x, d), (k,)),
        (lambda x: vmf.log_bessel_iv(15.0, x), (kpos,)),
        (lambda x: vmf.mean_cosine(x, d), (k,)),
        (lambda m, x, y: vmf.nll(m, x, y), (mu, k4, z)),
        (lambda x: vmf.gamma_log_prior(x, d, scaling="kappa_over_d"), (ell,)),
        (lambda x: vmf.gamma_log_prior(x, d, scaling="kappa"), (ell,)),
    ]
    for fn, inputs in cases:
        assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-5)
        assert torch.autograd.gradgradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-5)


def test_nll_gradient_signs():
    # A worse match must raise the NLL; κ's gradient is A_d(κ) − cos, so it pushes κ toward the data.
    d = 384
    mu = torch.nn.functional.normalize(torch.randn(1, d, dtype=F64), dim=-1)
    z = mu.clone()
    k = t64([100.0]).requires_grad_(True)
    (g,) = torch.autograd.grad(vmf.nll(mu, k, z).sum(), k)
    assert float(g) == pytest.approx(float(vmf.mean_cosine(t64(100.0), d)) - 1.0, rel=1e-10)
    assert float(g) < 0


# ---------------------------------------------------------------- float32 robustness

@pytest.mark.parametrize("d", [384, 512])
def test_float32_finite_over_full_range(d):
    k = torch.logspace(-6, 7, 400, dtype=torch.float32).requires_grad_(True)
    mu = torch.nn.functional.normalize(torch.randn(400, d), dim=-1)
    z = torch.nn.functional.normalize(mu + 0.3 * torch.randn(400, d), dim=-1)
    k64 = k.detach().double()
    for name, f32, f64 in [
        ("log_bessel_iv", vmf.log_bessel_iv(d / 2 - 1, k), vmf.log_bessel_iv(d / 2 - 1, k64)),
        ("log_normalizer", vmf.log_normalizer(k, d), vmf.log_normalizer(k64, d)),
        ("mean_cosine", vmf.mean_cosine(k, d), vmf.mean_cosine(k64, d)),
        ("nll", vmf.nll(mu, k, z), vmf.nll(mu.double(), k64, z.double())),
    ]:
        assert torch.isfinite(f32).all(), name
        (g,) = torch.autograd.grad(f32.sum(), k)
        assert torch.isfinite(g).all(), name
        # Error relative to the size of the terms that cancel (~ v + κ): float32 rounding of
        # s ≈ v + κ bounds the absolute error where the value itself crosses zero.
        scale = torch.maximum(f64.abs(), k64 + d / 2 - 1) if name != "mean_cosine" else f64.abs()
        rel = ((f32.detach().double() - f64).abs() / scale).max()
        assert float(rel) < 1e-6, (name, float(rel))


# ---------------------------------------------------------------- scipy

@pytest.mark.parametrize("d", [384, 512])
def test_agrees_with_scipy_logpdf_for_kappa_at_least_13(d):
    rng = np.random.default_rng(1)
    mu = rng.normal(size=d)
    mu /= np.linalg.norm(mu)
    for kappa in (13.0, 50.0, 400.0, 3000.0, 2e4):
        dist = vonmises_fisher(mu, kappa)
        # Points at a spread of cosines to μ (any unit z will do for a density check).
        z = mu + np.array([0.0, 0.05, 0.3, 1.0, 5.0])[:, None] * rng.normal(size=(5, d))
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        ref = dist.logpdf(z)
        got = -vmf.nll(torch.tensor(np.tile(mu, (5, 1))), t64([kappa] * 5), torch.tensor(z)).numpy()
        assert np.allclose(got, ref, rtol=1e-9, atol=1e-8), (kappa, got - ref)


def test_toy_fit_recovers_closed_form_ml_kappa():
    d, kappa_true, n = 64, 1000.0, 2000
    rng = np.random.default_rng(2)
    mu_true = rng.normal(size=d)
    mu_true /= np.linalg.norm(mu_true)
    z = vonmises_fisher(mu_true, kappa_true).rvs(n, random_state=rng)  # [n, d]
    rbar = np.linalg.norm(z.mean(0))
    # Maximum likelihood: μ̂ = mean direction, A_d(κ̂) = R̄, A_d from scipy's Bessel ratio (an oracle
    # independent of the expansion).
    kappa_ml = brentq(lambda k: ive(d / 2, k) / ive(d / 2 - 1, k) - rbar, 1.0, 1e6, xtol=1e-10)
    assert kappa_ml == pytest.approx(kappa_true, rel=0.1)

    zt = torch.tensor(z)
    m = torch.tensor(rng.normal(size=d), requires_grad=True)
    ell = torch.tensor(math.log(d), dtype=F64, requires_grad=True)
    opt = torch.optim.LBFGS([m, ell], lr=1.0, max_iter=100, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-10, tolerance_change=1e-12)

    def closure():
        opt.zero_grad()
        loss = vmf.nll(m.expand(n, d), torch.exp(ell).expand(n), zt).mean()
        loss.backward()
        return loss

    for _ in range(2):
        opt.step(closure)
    kappa_fit = float(torch.exp(ell.detach()))
    assert kappa_fit == pytest.approx(kappa_ml, rel=0.01)
    mu_hat = z.mean(0) / rbar
    assert float(torch.nn.functional.normalize(m.detach(), dim=0) @ torch.tensor(mu_hat)) > 0.99999


# ---------------------------------------------------------------- prior

@pytest.mark.parametrize("scaling", ["kappa_over_d", "kappa"])
@pytest.mark.parametrize("alpha,beta", [(2.0, 0.5), (3.5, 0.01), (1.0, 2.0)])
def test_prior_equals_torch_gamma_log_prob(scaling, alpha, beta):
    # Compared exactly: gamma_log_prior(ℓ) == Gamma(α, rate β).log_prob(x) with x = κ/d or κ
    # (density in x; no Jacobian to ℓ and no −log d term added).
    d = 384
    ell = torch.linspace(-4.0, 11.0, 40, dtype=F64)
    x = torch.exp(ell) / d if scaling == "kappa_over_d" else torch.exp(ell)
    ref = torch.distributions.Gamma(t64(alpha), t64(beta)).log_prob(x)
    got = vmf.gamma_log_prior(ell, d, alpha=alpha, beta=beta, scaling=scaling)
    assert torch.allclose(got, ref, rtol=1e-12, atol=1e-10)


def test_prior_gradient_and_modes():
    d = 512
    ell = torch.linspace(-3.0, 10.0, 50, dtype=F64).requires_grad_(True)
    lit = vmf.gamma_log_prior(ell, d, scaling="kappa")
    (g,) = torch.autograd.grad(lit.sum(), ell)
    # −∂/∂ℓ log p = −(α−1) + β·e^ℓ (docs-vmf.md), from ℓ directly.
    assert torch.allclose(-g, -(2.0 - 1.0) + 0.5 * torch.exp(ell.detach()), rtol=1e-12)
    # Mode of the prior in x: (α−1)/β = 2, i.e. κ = 2 literally, κ = 2d on κ/d.
    grid = torch.linspace(-2.0, 12.0, 20001, dtype=F64)
    for scaling, mode in (("kappa", 2.0), ("kappa_over_d", 2.0 * d)):
        best = grid[vmf.gamma_log_prior(grid, d, scaling=scaling).argmax()]
        assert math.exp(float(best)) == pytest.approx(mode, rel=2e-3)
    # Finite from ℓ even where κ itself would under/overflow float32 clamps.
    assert torch.isfinite(vmf.gamma_log_prior(torch.tensor([-80.0, 0.0, 11.0]), d)).all()


# ---------------------------------------------------------------- errors

def test_rejects_small_dimension_and_bad_arguments():
    k = t64([1.0])
    for d in (3, 16, 31):
        with pytest.raises(ConfigError, match="d"):
            vmf.log_normalizer(k, d)
        with pytest.raises(ValueError):
            vmf.mean_cosine(k, d)
        with pytest.raises(ConfigError):
            vmf.gamma_log_prior(k, d)
        with pytest.raises(ConfigError):
            vmf.nll(torch.ones(1, d), k, torch.ones(1, d))
    with pytest.raises(ConfigError, match="v"):
        vmf.log_bessel_iv(0.5, k)
    with pytest.raises(ConfigError, match="scaling"):
        vmf.gamma_log_prior(k, 64, scaling="scale")
    with pytest.raises(ConfigError, match="alpha"):
        vmf.gamma_log_prior(k, 64, alpha=0.0)
    with pytest.raises(ConfigError, match="beta"):
        vmf.gamma_log_prior(k, 64, beta=-1.0)
    with pytest.raises(ValueError, match="kappa"):
        vmf.nll(torch.ones(2, 64), t64([1.0]), torch.ones(2, 64))
