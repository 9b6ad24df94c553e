"""Quantiles of the risk layer's continuous density against a float64 brute-force root of the same
CDF (scipy's brentq on the closed-form mixture CDF), and their implicit-function-theorem gradient
against finite differences of that root."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import brentq
from scipy.stats import laplace, norm

from stereorisk.nn.risk import kernel_quantile, l1_risk, quantile

SIGMA = 1.1
TAUS = (0.02, 0.05, 0.25, 0.5, 0.75, 0.95, 0.98)


def cdf64(y: float, p: np.ndarray, d: np.ndarray, kernel: str) -> float:
    """The mixture's CDF at ``y`` in float64 (scipy's distributions: an independent implementation)."""
    # The paper's Laplacian kernel exp(-|t| / sigma) / (2 sigma): scale sigma.
    dist = laplace(scale=SIGMA) if kernel == "laplacian" else norm(scale=SIGMA)
    return float(np.sum(p * dist.cdf(y - d)))


def quantile64(p: np.ndarray, d: np.ndarray, tau: float, kernel: str) -> float:
    p = np.clip(p, 0, None) / np.clip(p, 0, None).sum()
    return brentq(lambda y: cdf64(y, p, d, kernel) - tau, d.min() - 50, d.max() + 50, xtol=1e-12)


def volume(rng: np.random.Generator, n: int = 12, h: int = 3, w: int = 4, shared: bool = False):
    logits = rng.normal(0, 2.0, (1, n, h, w))
    logits[:, rng.integers(0, n)] += 4.0  # one strong mode in most pixels, others broad or bimodal
    prob = torch.softmax(torch.tensor(logits), dim=1).float()
    if shared:
        disp = torch.arange(n, dtype=torch.float32) * 4.0
    else:
        start = torch.tensor(rng.uniform(0, 100, (1, 1, h, w)), dtype=torch.float32)
        step = torch.tensor(rng.uniform(0.2, 2.0, (1, 1, h, w)), dtype=torch.float32)
        disp = start + step * torch.arange(n, dtype=torch.float32).view(1, -1, 1, 1)
    return prob, disp


@pytest.mark.parametrize("kernel,uniform", [("laplacian", False), ("laplacian", True), ("gaussian", False)])
@pytest.mark.parametrize("shared,n", [(True, 12), (True, 47), (False, 12)])
def test_quantiles_match_a_float64_brute_force_root(kernel: str, uniform: bool, shared: bool, n: int) -> None:
    # uniform: the closed form (stereorisk.nn.laplace.exact_quantile), else the bisection; 47
    # hypotheses (prime) leave the closed form's last block padded
    prob, disp = volume(np.random.default_rng(3), n=n, shared=shared)
    dv = disp.view(1, -1, 1, 1).expand_as(prob) if shared else disp
    for tau in TAUS:
        got = quantile(prob, disp, tau, sigma=SIGMA, kernel=kernel, uniform=uniform)
        assert got.dtype == torch.float32 and got.shape == (1, 3, 4)
        for i in range(3):
            for j in range(4):
                ref = quantile64(prob[0, :, i, j].double().numpy(), dv[0, :, i, j].double().numpy(), tau, kernel)
                assert abs(float(got[0, i, j]) - ref) < 2e-3, (tau, i, j, float(got[0, i, j]), ref)


def test_the_median_is_the_l1_risk_minimiser_and_quantiles_are_ordered() -> None:
    prob, disp = volume(np.random.default_rng(4), n=24, h=5, w=6)
    for uniform in (False, True):
        median = quantile(prob, disp, 0.5, sigma=SIGMA, uniform=uniform)
        assert torch.allclose(median, l1_risk(prob, disp, sigma=SIGMA, iters=16), atol=1e-3)
        qs = torch.stack([quantile(prob, disp, t, sigma=SIGMA, uniform=uniform) for t in TAUS])
        assert bool((qs[1:] >= qs[:-1] - 1e-4).all())


@pytest.mark.parametrize("uniform,n", [(False, 8), (True, 8), (True, 11)])
def test_quantiles_reach_beyond_the_hypotheses_into_the_kernel_tails(uniform: bool, n: int) -> None:
    # All mass on one hypothesis: the density is the kernel itself, so its quantiles are the kernel's;
    # on the first or the last hypothesis, the closed form's two tails (11: its last block padded).
    disp = torch.arange(n, dtype=torch.float32) + 10.0
    for node in (0, n - 1, 3):
        prob = torch.zeros(1, n, 1, 1)
        prob[0, node] = 1.0
        for tau in (0.01, 0.05, 0.5, 0.95, 0.99):
            got = float(quantile(prob, disp, tau, sigma=SIGMA, uniform=uniform))
            assert abs(got - (10.0 + node + laplace(scale=SIGMA).ppf(tau))) < 1e-3, (node, tau, got)
        assert abs(kernel_quantile(tau, SIGMA, "gaussian") - norm(scale=SIGMA).ppf(tau)) < 1e-9


@pytest.mark.parametrize("uniform", [False, True])
def test_the_quantile_gradient_matches_finite_differences_of_the_float64_root(uniform: bool) -> None:
    rng = np.random.default_rng(5)
    n = 10
    logits = torch.tensor(rng.normal(0, 1.5, (1, n, 1, 1)), dtype=torch.float32, requires_grad=True)
    disp = torch.linspace(20.0, 32.0, n)
    for tau in (0.1, 0.5, 0.9):
        y = quantile(torch.softmax(logits, dim=1), disp, tau, sigma=SIGMA, uniform=uniform)
        (grad,) = torch.autograd.grad(y.sum(), logits)
        base = logits.detach().double().numpy()[0, :, 0, 0]

        def root(z: np.ndarray) -> float:
            p = np.exp(z - z.max())
            return quantile64(p / p.sum(), disp.double().numpy(), tau, "laplacian")

        eps = 1e-5
        fd = np.array([(root(base + eps * np.eye(n)[k]) - root(base - eps * np.eye(n)[k])) / (2 * eps) for k in range(n)])
        assert np.allclose(grad.numpy()[0, :, 0, 0], fd, atol=2e-3, rtol=2e-2), (tau, grad.numpy().ravel(), fd)


def test_bad_levels_are_refused() -> None:
    prob, disp = volume(np.random.default_rng(6))
    for tau in (0.0, 1.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="tau"):
            quantile(prob, disp, tau)
