"""The L1-risk disparity head of Stereo Risk (ICML 2024) and the expectation (L2) head.

Given a discrete distribution ``p`` over sorted disparity hypotheses ``d`` for every pixel, the
paper interpolates it into a continuous density with a kernel ``k`` of bandwidth ``sigma``,

    p(x) = sum_i p_i k(x, d_i),

and predicts the minimiser of the L1 risk ``F(y) = integral |y - x| p(x) dx``. ``F`` is convex, so
the minimiser is the zero of its derivative

    G(y) = dF/dy = sum_i p_i c(y - d_i),   c(t) = 2 * CDF_k(t) - 1 in [-1, 1],

which for the paper's Laplacian kernel is ``c(t) = sign(t) (1 - exp(-|t| / sigma))``. ``G`` is
non-decreasing with ``G(d_1) <= 0 <= G(d_N)``, so a bisection on ``[d_1, d_N]`` finds it
(Algorithm 1). The backward pass does not differentiate through the bisection: the implicit
function theorem applied to ``G(y, p) = 0`` gives

    dy/dp_i = -sigma * c(y - d_i) / max(sum_j p_j w(y - d_j), 0.1)
    dy/dd_i =  p_i w(y - d_i)     / max(sum_j p_j w(y - d_j), 0.1)

with ``w(t) = 2 sigma k(t)`` (``exp(-|t|/sigma)`` for the Laplacian), the clip being the paper's.

Units: ``disp`` and the output are in whatever unit the hypotheses use (the network uses
full-resolution pixels); ``sigma`` is in that same unit.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .config import KERNELS  # one list, also used to validate configs

__all__ = ["l1_risk", "expectation", "risk_value", "risk_gradient_terms", "KERNELS", "SOLVERS", "MAX_ADAPTIVE_ITERS"]

SOLVERS = ("bisect", "exact")

# Hard cap for the adaptive bisection. After ~30 halvings of a bracket of a few hundred pixels the
# bracket is below fp32 resolution, so further steps change nothing; the cap makes the loop end
# even where |G| <= tol can never be met (fp16-rounded inputs, pathological distributions).
MAX_ADAPTIVE_ITERS = 40

# The paper clips the IFT denominator to at least 0.1 to avoid huge gradients.
_DENOM_CLIP = 0.1


def _check_kernel(kernel: str) -> None:
    if kernel not in KERNELS:
        raise ValueError(f"unknown kernel {kernel!r}; choose one of {', '.join(KERNELS)}")


def _kernel_terms(t: Tensor, sigma: float, kernel: str) -> tuple[Tensor, Tensor]:
    """Return ``c(t) = 2 CDF(t) - 1`` and ``w(t) = 2 sigma k(t)`` for offsets ``t = y - d``."""
    if kernel == "laplacian":
        e = torch.exp(-t.abs() / sigma)
        return torch.sign(t) * (1.0 - e), e
    z = t / sigma
    return torch.erf(z / math.sqrt(2.0)), math.sqrt(2.0 / math.pi) * torch.exp(-0.5 * z * z)


def _g(y: Tensor, prob: Tensor, disp: Tensor, sigma: float, kernel: str) -> Tensor:
    """G(y) for y ``[B,H,W]``: ``[B,H,W]``."""
    c, _ = _kernel_terms(y.unsqueeze(1) - disp, sigma, kernel)
    return (prob * c).sum(dim=1)


def _sanitize(prob: Tensor, disp: Tensor) -> tuple[Tensor, Tensor]:
    """fp32 copies; non-finite or negative probabilities count as 0 and each pixel is renormalised.

    A pixel with no finite mass at all becomes uniform, so its L1 risk minimiser is the median of
    the hypotheses (for uniform spacing, the middle of the range) — finite, never NaN.
    """
    p = torch.nan_to_num(prob.float(), nan=0.0, posinf=0.0, neginf=0.0).clamp_min(0.0)
    mass = p.sum(dim=1, keepdim=True)
    uniform = torch.full_like(p, 1.0 / p.shape[1])
    p = torch.where(mass > 0, p / mass.clamp_min(torch.finfo(p.dtype).tiny), uniform)
    return p, disp.float()


def _as_volume(disp: Tensor, prob: Tensor) -> Tensor:
    """Hypotheses as a tensor broadcastable against ``prob`` ``[B,N,H,W]``."""
    if disp.dim() == 1:
        if disp.shape[0] != prob.shape[1]:
            raise ValueError(f"disp has {disp.shape[0]} hypotheses but prob has {prob.shape[1]}")
        return disp.view(1, -1, 1, 1)
    if disp.dim() != 4 or disp.shape[1] != prob.shape[1]:
        raise ValueError(f"disp must be [N] or [B,N,H,W] matching prob {tuple(prob.shape)}, got {tuple(disp.shape)}")
    return disp


def _bisect(prob: Tensor, disp: Tensor, sigma: float, tol: float, iters: int | None, kernel: str) -> Tensor:
    """Forward of Algorithm 1 on sanitised fp32 inputs; returns ``y`` ``[B,H,W]``.

    ``iters=K``: exactly K halvings with ``torch.where`` and no data-dependent control flow (the
    form exporters unroll into static graph ops), then one regula-falsi step inside the final
    bracket: ``y = lo + (hi - lo) * G(lo) / (G(lo) - G(hi))``, with ``G(lo) <= 0 <= G(hi)`` tracked
    through the halvings. The result stays inside the bracket (so within ``(d_N - d_1) / 2^K`` of the
    root, and in practice far closer) and, unlike a bracket midpoint, is a continuous function of
    ``prob``: a halving decision that flips between two runtimes because ``G(mid)`` is ~0 lands on
    the same answer either way, so exported graphs agree with eager PyTorch to float precision.
    ``iters=None``: Algorithm 1 as published — each pixel stops at the first midpoint with
    ``|G| <= tol`` (its output is that midpoint) — with a hard cap of ``MAX_ADAPTIVE_ITERS``.
    """
    shape = (prob.shape[0],) + tuple(prob.shape[2:])
    lo = disp.amin(dim=1).expand(shape)  # [B,H,W]; sorted hypotheses, so d_1 and d_N
    hi = disp.amax(dim=1).expand(shape)
    if iters is not None:
        g_lo = _g(lo, prob, disp, sigma, kernel)  # <= 0
        g_hi = _g(hi, prob, disp, sigma, kernel)  # >= 0
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            g = _g(mid, prob, disp, sigma, kernel)
            right = g > 0
            hi, g_hi = torch.where(right, mid, hi), torch.where(right, g, g_hi)
            lo, g_lo = torch.where(right, lo, mid), torch.where(right, g_lo, g)
        span = g_hi - g_lo
        t = torch.where(span > 0, -g_lo / span.clamp_min(torch.finfo(span.dtype).tiny), torch.full_like(span, 0.5))
        return lo + t.clamp(0.0, 1.0) * (hi - lo)
    out = 0.5 * (lo + hi)
    done = torch.zeros(shape, dtype=torch.bool, device=prob.device)
    for _ in range(MAX_ADAPTIVE_ITERS):
        mid = 0.5 * (lo + hi)
        g = _g(mid, prob, disp, sigma, kernel)
        newly = ~done & (g.abs() <= tol)
        out = torch.where(done, out, mid)
        done = done | newly
        if bool(done.all()):
            break
        right = g > 0
        hi = torch.where(right, mid, hi)
        lo = torch.where(right, lo, mid)
    return out


def _exact(prob: Tensor, disp: Tensor, sigma: float) -> Tensor:
    """Closed-form minimiser for the Laplacian kernel and uniformly spaced hypotheses; ``[B,H,W]``.

    With ``d_k = d_0 + k D``, ``a = D / sigma``, ``r = exp(-a)``, ``C_k = sum_{i<=k} p_i``,
    ``A_k = sum_{i<=k} p_i r^(k-i)`` and ``B_k = sum_{i>=k} p_i r^(i-k)``, on ``[d_k, d_{k+1}]``

        G(y) = (2 C_k - 1) - A_k u + r B_{k+1} / u,   u = exp(-(y - d_k) / sigma) in [r, 1],

    so ``G(d_k) = 2 C_k - 1 - A_k + r B_{k+1}`` at every node at once, the root's interval is
    ``k* = #{k : G(d_k) <= 0} - 1`` (G is non-decreasing), and ``u`` is the positive root of
    ``A u^2 - (2C - 1) u - r B = 0``, written in the form without cancellation for either sign of
    ``2C - 1``; then ``y = d_k* - sigma ln u``. Every step is a standard tensor op (cumulative sums,
    a gather), so exported graphs need no loop.

    ``A`` and ``B`` come from cumulative sums of ``p_i exp(+-i a)``, rescaled by ``exp(-+k a)``: all
    terms positive, so no cancellation, but the factors reach ``exp((d_N - d_1) / sigma)``, which is
    why this runs in float64 (exact up to a range of ~700 sigma; 192 px at sigma 1.1 is 175).
    ``disp`` ``[1,N,1,1]`` or ``[B,N,H,W]``, uniformly spaced per pixel, ``N >= 2``.
    """
    n = prob.shape[1]
    p = prob.double()
    d = disp.double()
    d0 = d[:, :1]
    step = d[:, 1:2] - d0  # D, per pixel or shared
    a = step / sigma
    k = torch.arange(n, device=prob.device, dtype=torch.float64).view(1, -1, 1, 1)
    ka = k * a
    c = torch.cumsum(p, dim=1)
    big = torch.cumsum(p * torch.exp(ka), dim=1)  # sum_{i<=k} p_i e^{i a}
    A = torch.exp(-ka) * big
    tail = torch.flip(torch.cumsum(torch.flip(p * torch.exp(-ka), [1]), dim=1), [1])  # sum_{i>=k} p_i e^{-i a}
    B = torch.exp(ka) * tail
    r = torch.exp(-a)
    b_next = torch.cat([B[:, 1:], torch.zeros_like(B[:, :1])], dim=1)  # B_{k+1}, 0 past the end
    g_nodes = 2.0 * c - 1.0 - A + r * b_next
    kstar = ((g_nodes <= 0).sum(dim=1, keepdim=True) - 1).clamp(0, n - 2)  # [B,1,H,W]
    ck, ak, bk = (torch.gather(t, 1, kstar) for t in (c, A, b_next))  # [B,1,H,W] at the root's interval
    rr = r.expand_as(ck)
    lin = 2.0 * ck - 1.0
    sq = torch.sqrt(lin * lin + 4.0 * ak * rr * bk)
    u = torch.where(lin >= 0, (lin + sq) / (2.0 * ak).clamp_min(1e-300), 2.0 * rr * bk / (sq - lin).clamp_min(1e-300))
    u = torch.minimum(torch.maximum(u, rr), torch.ones_like(u))
    dk = d0 + kstar.to(torch.float64) * step
    y = dk - sigma * torch.log(u)
    return y[:, 0].float()


def _solve(prob: Tensor, disp: Tensor, sigma: float, tol: float, iters: int | None, kernel: str, solver: str) -> Tensor:
    if solver == "exact":
        return _exact(prob, disp, sigma)
    return _bisect(prob, disp, sigma, tol, iters, kernel)


def risk_gradient_terms(y: Tensor, prob: Tensor, disp: Tensor, sigma: float, kernel: str) -> tuple[Tensor, Tensor]:
    """IFT derivatives ``dy/dp`` and ``dy/dd``, both ``[B,N,H,W]``, at the minimiser ``y`` ``[B,H,W]``."""
    c, w = _kernel_terms(y.unsqueeze(1) - disp, sigma, kernel)
    denom = (prob * w).sum(dim=1, keepdim=True).clamp_min(_DENOM_CLIP)
    return -sigma * c / denom, prob * w / denom


class _L1Risk(torch.autograd.Function):
    """Bisection forward, implicit-function-theorem backward (no gradient through the steps)."""

    @staticmethod
    def forward(ctx, prob, disp, sigma, tol, iters, kernel, solver):  # noqa: D401 - autograd signature
        p, d = _sanitize(prob.detach(), disp.detach())
        d = _as_volume(d, p)
        y = _solve(p, d, sigma, tol, iters, kernel, solver)
        ctx.save_for_backward(y, p, d)
        ctx.cfg = (sigma, kernel, disp.dim(), tuple(disp.shape))
        return y

    @staticmethod
    def backward(ctx, grad_y):
        y, p, d = ctx.saved_tensors
        sigma, kernel, disp_dim, disp_shape = ctx.cfg
        dy_dp, dy_dd = risk_gradient_terms(y, p, d, sigma, kernel)
        g = grad_y.float().unsqueeze(1)
        grad_p = grad_d = None
        if ctx.needs_input_grad[0]:
            grad_p = g * dy_dp
        if ctx.needs_input_grad[1]:
            grad_d = g * dy_dd
            if disp_dim == 1:  # shared hypotheses: sum over batch and pixels
                grad_d = grad_d.sum(dim=(0, 2, 3)).reshape(disp_shape)
        return grad_p, grad_d, None, None, None, None, None


def l1_risk(
    prob: Tensor,
    disp: Tensor,
    *,
    sigma: float = 1.1,
    tol: float = 0.1,
    iters: int | None = None,
    kernel: str = "laplacian",
    solver: str = "bisect",
) -> Tensor:
    """Minimise the continuous L1 risk of each pixel's disparity distribution.

    Args:
        prob: ``[B,N,H,W]`` probabilities over N hypotheses (a softmax over dim 1). Any dtype; the
            computation runs in fp32 even under autocast. Non-finite or negative entries count as 0
            and every pixel is renormalised; a pixel with no valid mass is treated as uniform.
        disp: hypotheses sorted ascending, ``[N]`` (shared by all pixels) or ``[B,N,H,W]`` (per pixel),
            e.g. in full-resolution pixels.
        sigma: kernel bandwidth, in the unit of ``disp`` (paper: 1.1).
        tol: stopping tolerance on ``|G|`` for the adaptive bisection (paper: 0.1).
        iters: ``None`` for the adaptive bisection of Algorithm 1 (capped at ``MAX_ADAPTIVE_ITERS``
            steps); an int K for exactly K unrolled steps with no data-dependent control flow, then
            a regula-falsi step in the final bracket (the exportable form; 11 steps put a 192 px
            range within 0.05 px of the minimiser).
        kernel: ``"laplacian"`` (the paper's) or ``"gaussian"`` (the paper's kernel ablation).
        solver: ``"bisect"`` (Algorithm 1, the paper's) or ``"exact"``: the closed-form minimiser
            (Laplacian kernel, hypotheses uniformly spaced per pixel, as both network stages use; no
            iterations, ``tol``/``iters`` unused). Both share the IFT backward.

    Returns:
        ``[B,H,W]`` fp32 disparity in the unit of ``disp``, inside ``[d_1, d_N]``. Differentiable with
        respect to ``prob`` (and ``disp``) through the implicit-function-theorem gradient.
    """
    _check_kernel(kernel)
    if prob.dim() != 4:
        raise ValueError(f"prob must be [B,N,H,W], got shape {tuple(prob.shape)}")
    if iters is not None and iters < 1:
        raise ValueError(f"iters must be a positive integer or None, got {iters}")
    if sigma <= 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; choose one of {', '.join(SOLVERS)}")
    if solver == "exact" and (kernel != "laplacian" or prob.shape[1] < 2):
        raise ValueError("solver='exact' needs the Laplacian kernel and at least 2 hypotheses")
    with torch.autocast(device_type=prob.device.type, enabled=False):
        needs_grad = torch.is_grad_enabled() and (prob.requires_grad or disp.requires_grad)
        if needs_grad:
            return _L1Risk.apply(prob, disp, float(sigma), float(tol), iters, kernel, solver)
        # Inference / export: plain tensor ops, so tracers see (and unroll) the bisection itself.
        p, d = _sanitize(prob, disp)
        return _solve(p, _as_volume(d, p), float(sigma), float(tol), iters, kernel, solver)


def _abs_moment(t: Tensor, sigma: float, kernel: str) -> Tensor:
    """``phi(t) = E|t - X|`` for ``X`` drawn from the kernel centred at 0 (the antiderivative of ``c``)."""
    if kernel == "laplacian":
        a = t.abs()
        return a + sigma * torch.exp(-a / sigma)
    z = t / sigma
    return t * torch.erf(z / math.sqrt(2.0)) + sigma * math.sqrt(2.0 / math.pi) * torch.exp(-0.5 * z * z)


def risk_value(y: Tensor, prob: Tensor, disp: Tensor, *, sigma: float = 1.1, kernel: str = "laplacian") -> Tensor:
    """The continuous L1 risk ``F(y) = integral |y - x| p(x) dx`` at ``y`` ``[B,H,W]``; ``[B,H,W]`` fp32.

    At the L1-risk minimiser (:func:`l1_risk`'s output) this is each pixel's minimum risk: the
    expected absolute disparity error under the network's own distribution, in the unit of
    ``disp`` (full-resolution pixels in the network). Low where one sharp mode dominates, high for
    broad or multi-modal distributions, so it serves as a per-pixel confidence. Unlike the
    minimiser, the minimum value is a continuous function of ``prob`` even where two modes have
    equal mass. ``prob``/``disp`` as for :func:`l1_risk` (sanitised the same way).
    """
    _check_kernel(kernel)
    with torch.autocast(device_type=prob.device.type, enabled=False):
        p, d = _sanitize(prob, disp)
        d = _as_volume(d, p)
        return (p * _abs_moment(y.float().unsqueeze(1) - d, float(sigma), kernel)).sum(dim=1)


def expectation(prob: Tensor, disp: Tensor) -> Tensor:
    """The expectation head ``sum_i p_i d_i`` (the squared-L2 risk minimiser), ``[B,H,W]`` fp32.

    ``prob`` ``[B,N,H,W]``; ``disp`` ``[N]`` or ``[B,N,H,W]``. Runs in fp32 under autocast. Unlike
    :func:`l1_risk`, inputs are not sanitised: a NaN probability propagates, as in every public
    expectation-head implementation, so that training notices it.
    """
    if prob.dim() != 4:
        raise ValueError(f"prob must be [B,N,H,W], got shape {tuple(prob.shape)}")
    with torch.autocast(device_type=prob.device.type, enabled=False):
        p = prob.float()
        return (p * _as_volume(disp.float(), p)).sum(dim=1)
