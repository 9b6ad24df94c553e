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

The Huber risk of the paper's loss ablation (:func:`huber_risk`) replaces ``|y - x|`` by
``huber_beta(y - x)`` (``t^2 / (2 beta)`` for ``|t| <= beta``, else ``|t| - beta / 2``; ``beta -> 0``
is the L1 risk, ``beta -> inf`` the expectation). Its derivative, scaled by ``1 / beta`` so that it
stays in ``[-1, 1]`` like the L1 one, is again ``G(y) = sum_i p_i c_beta(y - d_i)`` with

    c_beta(t) = E[clamp((t - X) / beta, -1, 1)] = (phi(t + beta) - phi(t - beta)) / (2 beta),

``phi(t) = E|t - X|`` for ``X`` drawn from the kernel (:func:`_abs_moment`), because
``clamp(s, -b, b) = (|s + b| - |s - b|) / 2``. ``c_beta`` is non-decreasing, so the same bisection
and the same IFT backward apply, with ``w_beta(t) = sigma (c(t + beta) - c(t - beta)) / (2 beta)``.

Units: ``disp`` and the output are in whatever unit the hypotheses use (the network uses
full-resolution pixels); ``sigma`` and ``beta`` are in that same unit.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from statistics import NormalDist
from typing import Callable, Iterator

import torch
from torch import Tensor

from stereorisk.errors import StereoRiskError
from stereorisk.config import KERNELS  # one list, also used to validate configs
from stereorisk.nn.laplace import exact_minimiser, exact_quantile, fast_g

__all__ = ["l1_risk", "huber_risk", "expectation", "disparity_head", "risk_value", "risk_gradient_terms", "KERNELS",
           "SOLVERS", "MAX_ADAPTIVE_ITERS", "count_iterations", "quantile", "kernel_quantile", "QUANTILE_ITERS"]

SOLVERS = ("bisect", "exact")

# Hard cap for the adaptive bisection. After ~30 halvings of a bracket of a few hundred pixels the
# bracket is below fp32 resolution, so further steps change nothing; the cap makes the loop end
# even where |G| <= tol can never be met (fp16-rounded inputs, pathological distributions).
MAX_ADAPTIVE_ITERS = 40

# The paper clips the IFT denominator to at least 0.1 to avoid huge gradients.
_DENOM_CLIP = 0.1


class IterationCounts:
    """Per-pixel step counts of the adaptive bisection (both stages, every call), collected by
    :func:`count_iterations`: ``mean`` and ``max`` steps per pixel solve, ``pixels`` solves."""

    def __init__(self) -> None:
        self.pixels, self.total, self.max = 0, 0, 0

    def add(self, counts: Tensor) -> None:
        self.pixels += counts.numel()
        self.total += int(counts.sum())
        self.max = max(self.max, int(counts.max())) if counts.numel() else self.max

    @property
    def mean(self) -> float:
        return self.total / self.pixels if self.pixels else float("nan")


_COUNTERS: list[IterationCounts] = []


@contextmanager
def count_iterations() -> Iterator[IterationCounts]:
    """Within the block, every adaptive bisection (``iters=None``) records how many halvings each
    pixel took to reach ``|G| <= tol`` (``MAX_ADAPTIVE_ITERS`` where it never did): the paper's
    tolerance ablation reports these counts. Off by default (counting costs a pass per step)."""
    counts = IterationCounts()
    _COUNTERS.append(counts)
    try:
        yield counts
    finally:
        _COUNTERS.remove(counts)


def _check_kernel(kernel: str) -> None:
    if kernel not in KERNELS:
        raise StereoRiskError(f"unknown kernel {kernel!r}; choose one of {', '.join(KERNELS)}")


def _check_head_args(prob: Tensor, iters: int | None, sigma: float, kernel: str) -> None:
    """A ``StereoRiskError`` for arguments no head takes: an unknown kernel, ``prob`` not ``[B,N,H,W]``,
    ``iters`` < 1, ``sigma`` <= 0."""
    _check_kernel(kernel)
    if prob.dim() != 4:
        raise StereoRiskError(f"prob must be [B,N,H,W], got shape {tuple(prob.shape)}")
    if iters is not None and iters < 1:
        raise StereoRiskError(f"iters must be a positive integer or None, got {iters}")
    if sigma <= 0:
        raise StereoRiskError(f"sigma must be > 0, got {sigma}")


def _slope_scale(sigma: float, beta: float) -> float:
    """How much flatter the Huber ``G`` is than the L1 one: its slope ``sum_j p_j w_j / sigma`` peaks
    at ``~1 / max(sigma, beta)`` instead of ``1 / sigma``. The paper gives the L1 risk's tolerance
    (0.1) and IFT-denominator clip (0.1) only; the Huber head scales both by this factor (our
    choice), so that ``|G| <= tol`` means the same distance in pixels and a large ``beta`` keeps the
    expectation's gradient ``d_i - y`` instead of a clipped one."""
    return 1.0 if beta <= 0 else min(1.0, sigma / beta)


def _kernel_terms(t: Tensor, sigma: float, kernel: str, beta: float = 0.0) -> tuple[Tensor, Tensor]:
    """Return ``c(t) = 2 CDF(t) - 1`` and ``w(t) = 2 sigma k(t)`` for offsets ``t = y - d``;
    with ``beta > 0`` the Huber forms ``c_beta`` and ``w_beta`` (module docstring)."""
    if beta > 0:
        c_hi, _ = _kernel_terms(t + beta, sigma, kernel)
        c_lo, _ = _kernel_terms(t - beta, sigma, kernel)
        # phi(t + b) - phi(t - b) = (|t + b| - |t - b|) + excess terms, and the first part is
        # 2 clamp(t, -b, b): exact in fp32, where the direct difference of two ~190 px values is not.
        up, down = (t + beta).abs(), (t - beta).abs()
        c = t.clamp(-beta, beta) / beta + (_abs_excess(up, sigma, kernel) - _abs_excess(down, sigma, kernel)) / (2.0 * beta)
        return c.clamp(-1.0, 1.0), (sigma / (2.0 * beta)) * (c_hi - c_lo)
    if kernel == "laplacian":
        e = torch.exp(-t.abs() / sigma)
        # sign(t) (1 - e) as a select (0 at t = 0 either way): exports then need no Sign operator
        return torch.where(t >= 0, 1.0 - e, e - 1.0), e
    z = t / sigma
    return torch.erf(z / math.sqrt(2.0)), math.sqrt(2.0 / math.pi) * torch.exp(-0.5 * z * z)


def _g(y: Tensor, prob: Tensor, disp: Tensor, sigma: float, kernel: str, beta: float = 0.0) -> Tensor:
    """G(y) for y ``[B,H,W]``: ``[B,H,W]``."""
    c, _ = _kernel_terms(y.unsqueeze(1) - disp, sigma, kernel, beta)
    return (prob * c).sum(dim=1)


def _clean(prob: Tensor) -> Tensor:
    """fp32 copy with non-finite or negative probabilities set to 0 (not renormalised)."""
    p = prob.float()
    if torch.onnx.is_in_onnx_export():
        # The same values without nan_to_num, which ONNX exporters lower through float64 casts
        # (IsInf on double); twice the passes, so eager keeps nan_to_num.
        return torch.where((p >= 0) & (p < math.inf), p, torch.zeros((), dtype=p.dtype, device=p.device))
    return torch.nan_to_num(p, nan=0.0, posinf=0.0, neginf=0.0).clamp_min_(0.0)


def _sanitize(prob: Tensor, disp: Tensor) -> tuple[Tensor, Tensor]:
    """fp32 copies; non-finite or negative probabilities count as 0 and each pixel is renormalised.

    A pixel with no finite mass at all becomes uniform, so its L1 risk minimiser is the median of
    the hypotheses (for uniform spacing, the middle of the range) — finite, never NaN.
    """
    p = _clean(prob)
    mass = p.sum(dim=1, keepdim=True)
    inv = torch.where(mass > 0, 1.0 / mass.clamp_min(torch.finfo(p.dtype).tiny), torch.zeros_like(mass))
    fill = torch.where(mass > 0, torch.zeros_like(mass), torch.full_like(mass, 1.0 / p.shape[1]))
    return torch.addcmul(fill, p, inv), disp.float()  # one pass over the volume: p / mass, or uniform


def _as_volume(disp: Tensor, prob: Tensor) -> Tensor:
    """Hypotheses as a tensor broadcastable against ``prob`` ``[B,N,H,W]``."""
    if disp.dim() == 1:
        if disp.shape[0] != prob.shape[1]:
            raise StereoRiskError(f"disp has {disp.shape[0]} hypotheses but prob has {prob.shape[1]}")
        return disp.view(1, -1, 1, 1)
    if disp.dim() != 4 or disp.shape[1] != prob.shape[1]:
        raise StereoRiskError(f"disp must be [N] or [B,N,H,W] matching prob {tuple(prob.shape)}, got {tuple(disp.shape)}")
    return disp


def _bisect(prob: Tensor, disp: Tensor, sigma: float, tol: float, iters: int | None, kernel: str,
            g: Callable[[Tensor], Tensor] | None = None, beta: float = 0.0, target: float = 0.0,
            shift: float = 0.0) -> Tensor:
    """Forward of Algorithm 1 on sanitised fp32 inputs; returns ``y`` ``[B,H,W]``.

    ``g`` evaluates ``G`` at ``y`` ``[B,H,W]``; by default directly, a pass over all hypotheses
    (:func:`_g`), for uniform Laplacian grids from prefix sums (:func:`fast_g`).

    ``iters=K``: exactly K halvings with ``torch.where`` and no data-dependent control flow (the
    form exporters unroll into static graph ops), then one regula-falsi step inside the final
    bracket: ``y = lo + (hi - lo) * G(lo) / (G(lo) - G(hi))``, with ``G(lo) <= 0 <= G(hi)`` tracked
    through the halvings. The result stays inside the bracket (so within ``(d_N - d_1) / 2^K`` of the
    root, and in practice far closer) and, unlike a bracket midpoint, is a continuous function of
    ``prob``: a halving decision that flips between two runtimes because ``G(mid)`` is ~0 lands on
    the same answer either way, so exported graphs agree with eager PyTorch to float precision.
    ``iters=None``: Algorithm 1 as published — each pixel stops at the first midpoint with
    ``|G| <= tol`` (its output is that midpoint) — with a hard cap of ``MAX_ADAPTIVE_ITERS``.

    ``target``/``shift``: the root of ``G(y) = target`` on ``[d_1 + shift, d_N + shift]`` instead
    (a quantile, :func:`quantile`: ``target = 2 tau - 1``, ``shift`` the kernel's own tau-quantile).
    """
    if g is None:
        g = lambda y: _g(y, prob, disp, sigma, kernel, beta) - target  # noqa: E731
    shape = (prob.shape[0],) + tuple(prob.shape[2:])
    lo = disp.amin(dim=1).expand(shape) + shift  # [B,H,W]; sorted hypotheses, so d_1 and d_N
    hi = disp.amax(dim=1).expand(shape) + shift
    if iters is not None:
        g_lo = g(lo)  # <= 0
        g_hi = g(hi)  # >= 0
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            g_mid = g(mid)
            right = g_mid > 0
            hi, g_hi = torch.where(right, mid, hi), torch.where(right, g_mid, g_hi)
            lo, g_lo = torch.where(right, lo, mid), torch.where(right, g_lo, g_mid)
        span = g_hi - g_lo
        t = torch.where(span > 0, -g_lo / span.clamp_min(torch.finfo(span.dtype).tiny), torch.full_like(span, 0.5))
        return lo + t.clamp(0.0, 1.0) * (hi - lo)
    out = 0.5 * (lo + hi)
    done = torch.zeros(shape, dtype=torch.bool, device=prob.device)
    steps = torch.full(shape, MAX_ADAPTIVE_ITERS, dtype=torch.int32, device=prob.device) if _COUNTERS else None
    for i in range(MAX_ADAPTIVE_ITERS):
        mid = 0.5 * (lo + hi)
        g_mid = g(mid)
        newly = ~done & (g_mid.abs() <= tol)
        out = torch.where(done, out, mid)
        done = done | newly
        if steps is not None:
            steps = torch.where(newly, torch.full_like(steps, i + 1), steps)
        if bool(done.all()):
            break
        right = g_mid > 0
        hi = torch.where(right, mid, hi)
        lo = torch.where(right, lo, mid)
    for counter in _COUNTERS:
        counter.add(steps)
    return out


def _solve(prob: Tensor, disp: Tensor, sigma: float, tol: float, iters: int | None, kernel: str, solver: str,
           uniform: bool = False, beta: float = 0.0) -> Tensor:
    """The minimiser ``[B,H,W]`` of normalised fp32 ``prob`` on hypotheses ``disp`` (volume form)."""
    if beta > 0:  # Huber risk: the direct G (the prefix sums hold for the L1 risk only)
        return _bisect(prob, disp, sigma, tol * _slope_scale(sigma, beta), iters, kernel, beta=beta)
    if solver == "exact":
        return exact_minimiser(prob, disp, sigma)
    if uniform and kernel == "laplacian" and prob.shape[1] >= 2:
        return _bisect(prob, disp, sigma, tol, iters, kernel, g=fast_g(prob, disp, sigma))
    return _bisect(prob, disp, sigma, tol, iters, kernel)


def risk_gradient_terms(y: Tensor, prob: Tensor, disp: Tensor, sigma: float, kernel: str,
                        beta: float = 0.0, tau: float = 0.5) -> tuple[Tensor, Tensor]:
    """IFT derivatives ``dy/dp`` and ``dy/dd``, both ``[B,N,H,W]``, at the minimiser ``y`` ``[B,H,W]``
    (``beta > 0``: of the Huber risk; ``tau``: at the ``tau``-quantile, the root of ``G = 2 tau - 1``,
    where ``c`` becomes ``c + 1 - 2 tau``: the same formula at ``tau = 0.5``)."""
    c, w = _kernel_terms(y.unsqueeze(1) - disp, sigma, kernel, beta)
    if tau != 0.5:
        c = c + (1.0 - 2.0 * tau)
    denom = (prob * w).sum(dim=1, keepdim=True).clamp_min(_DENOM_CLIP * _slope_scale(sigma, beta))
    return -sigma * c / denom, prob * w / denom


class _L1Risk(torch.autograd.Function):
    """Bisection forward, implicit-function-theorem backward (no gradient through the steps)."""

    @staticmethod
    def forward(ctx, prob, disp, sigma, tol, iters, kernel, solver, uniform, beta, tau=0.5):  # autograd signature
        p, d = _sanitize(prob.detach(), disp.detach())
        d = _as_volume(d, p)
        y = _solve(p, d, sigma, tol, iters, kernel, solver, uniform, beta) if tau == 0.5 else \
            _quantile_root(p, d, tau, sigma, iters, kernel, uniform)
        ctx.save_for_backward(y, p, d)
        ctx.cfg = (sigma, kernel, disp.dim(), tuple(disp.shape), beta, tau)
        return y

    @staticmethod
    def backward(ctx, grad_y):
        y, p, d = ctx.saved_tensors
        sigma, kernel, disp_dim, disp_shape, beta, tau = ctx.cfg
        dy_dp, dy_dd = risk_gradient_terms(y, p, d, sigma, kernel, beta, tau)
        g = grad_y.float().unsqueeze(1)
        grad_p = grad_d = None
        if ctx.needs_input_grad[0]:
            grad_p = g * dy_dp
        if ctx.needs_input_grad[1]:
            grad_d = g * dy_dd
            if disp_dim == 1:  # shared hypotheses: sum over batch and pixels
                grad_d = grad_d.sum(dim=(0, 2, 3)).reshape(disp_shape)
        return grad_p, grad_d, None, None, None, None, None, None, None, None


def l1_risk(
    prob: Tensor,
    disp: Tensor,
    *,
    sigma: float = 1.1,
    tol: float = 0.1,
    iters: int | None = None,
    kernel: str = "laplacian",
    solver: str = "bisect",
    uniform: bool = False,
    beta: float = 0.0,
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
            iterations, ``tol``/``iters`` unused). Both share the IFT backward. Both run in fp32:
            no float64 op, so exported graphs run on every runtime (TensorRT has no float64).
        beta: 0 for the L1 risk; ``> 0`` minimises the Huber risk instead (:func:`huber_risk`).
        uniform: the caller guarantees uniformly spaced hypotheses (shared or per pixel; the
            network's grids are). The bisection with the Laplacian kernel then evaluates ``G`` in
            closed form from prefix sums (the same values, ~10x faster for 192 hypotheses) instead
            of a pass over all hypotheses per step. ``solver="exact"`` always assumes it.

    Returns:
        ``[B,H,W]`` fp32 disparity in the unit of ``disp``, inside ``[d_1, d_N]``. Differentiable with
        respect to ``prob`` (and ``disp``) through the implicit-function-theorem gradient.
    """
    _check_head_args(prob, iters, sigma, kernel)
    if solver not in SOLVERS:
        raise StereoRiskError(f"unknown solver {solver!r}; choose one of {', '.join(SOLVERS)}")
    if solver == "exact" and (kernel != "laplacian" or prob.shape[1] < 2):
        raise StereoRiskError("solver='exact' needs the Laplacian kernel and at least 2 hypotheses")
    if not (isinstance(beta, (int, float)) and math.isfinite(beta) and 0 <= beta <= 1024):
        raise StereoRiskError(f"beta must be a number in [0, 1024], got {beta!r}")
    if beta > 0 and solver != "bisect":
        raise StereoRiskError("the Huber risk has no closed-form solver: use solver='bisect'")
    beta = float(beta)
    with torch.autocast(device_type=prob.device.type, enabled=False):
        needs_grad = torch.is_grad_enabled() and (prob.requires_grad or disp.requires_grad)
        if needs_grad:
            return _L1Risk.apply(prob, disp, float(sigma), float(tol), iters, kernel, solver, bool(uniform), beta)
        # Inference / export: plain tensor ops, so tracers see (and unroll) the bisection itself.
        if solver == "exact":  # works on unnormalised mass: one pass less
            return exact_minimiser(_clean(prob), _as_volume(disp.float(), prob), float(sigma))
        p, d = _sanitize(prob, disp)
        return _solve(p, _as_volume(d, p), float(sigma), float(tol), iters, kernel, solver, bool(uniform), beta)


def huber_risk(prob: Tensor, disp: Tensor, *, beta: float, sigma: float = 1.1, tol: float = 0.1,
               iters: int | None = None, kernel: str = "laplacian") -> Tensor:
    """Minimise the continuous Huber risk ``integral huber_beta(y - x) p(x) dx`` per pixel (the
    paper's loss ablation: ``beta`` 1, 4, 10 px between the L1 risk, ``beta -> 0``, and the
    expectation, ``beta -> inf``).

    The bisection of :func:`l1_risk` on the Huber derivative (module docstring) with the same
    stopping rule (``|G| <= tol``, ``G`` in ``[-1, 1]``; ``tol`` scaled by ``min(1, sigma / beta)``,
    :func:`_slope_scale`), the same fixed-``iters`` exportable form
    and the same implicit-function-theorem backward. ``prob`` ``[B,N,H,W]``, ``disp`` ``[N]`` or
    ``[B,N,H,W]`` sorted; ``beta > 0`` and ``sigma`` in the unit of ``disp``. Returns ``[B,H,W]`` fp32.
    """
    if not (isinstance(beta, (int, float)) and beta > 0):
        raise StereoRiskError(f"the Huber risk needs beta > 0, got {beta!r}")
    return l1_risk(prob, disp, sigma=sigma, tol=tol, iters=iters, kernel=kernel, beta=beta)


# Fixed halvings of a quantile's bracket when the caller gives none: the tails' slope is too small
# for the adaptive rule's |G| <= tol (0.1 in G at tau = 0.05 is a CDF error of 0.05, the level
# itself), so quantiles always take the unrolled form; 16 halvings of 192 px leave 0.003 px.
QUANTILE_ITERS = 16


def kernel_quantile(tau: float, sigma: float, kernel: str = "laplacian") -> float:
    """The ``tau``-quantile of the kernel centred at 0 (px, the unit of ``sigma``): Laplacian
    ``sigma ln(2 tau)`` below the median, ``-sigma ln(2 (1 - tau))`` above; Gaussian ``sigma z_tau``."""
    _check_kernel(kernel)
    if kernel == "laplacian":
        return sigma * math.log(2.0 * tau) if tau <= 0.5 else -sigma * math.log(2.0 * (1.0 - tau))
    return sigma * NormalDist().inv_cdf(tau)


def _quantile_root(p: Tensor, d: Tensor, tau: float, sigma: float, iters: int | None, kernel: str,
                   uniform: bool = False) -> Tensor:
    """The root of ``F(y) = tau`` on sanitised fp32 ``p`` and volume-form ``d``; ``[B,H,W]``.

    ``uniform`` (the caller guarantees uniformly spaced hypotheses) with the Laplacian kernel: in
    closed form (:func:`~stereorisk.nn.laplace.exact_quantile`, tails included; ``iters`` unused),
    at the exact median's cost (a fifth of the 11-step bisection's, docs/benchmark.md). Otherwise ``F(y) = (G(y) + 1) / 2`` is the density's CDF.
    Since ``CDF_k(y - d_N) <= F(y) <= CDF_k(y - d_1)``,
    the root lies in ``[d_1 + q, d_N + q]``, ``q`` the kernel's own ``tau``-quantile: the bisection's
    bracket, so the tails beyond the hypotheses are covered exactly. ``G`` is evaluated directly
    (a pass over the hypotheses per step)."""
    if uniform and kernel == "laplacian" and p.shape[1] >= 2:
        return exact_quantile(p, d, sigma, tau)
    return _bisect(p, d, sigma, 0.0, iters or QUANTILE_ITERS, kernel, target=2.0 * tau - 1.0,
                   shift=kernel_quantile(tau, sigma, kernel))


def quantile(prob: Tensor, disp: Tensor, tau: float, *, sigma: float = 1.1, iters: int | None = None,
             kernel: str = "laplacian", uniform: bool = False) -> Tensor:
    """The ``tau``-quantile of each pixel's continuous density ``p(x) = sum_i p_i k(x, d_i)``.

    ``F(y) = integral_{-inf}^y p(x) dx = (G(y) + 1) / 2`` with :func:`l1_risk`'s ``G``, so the
    quantile is the root of ``G(y) = 2 tau - 1`` (``tau = 0.5``: the L1-risk minimiser, which
    :func:`l1_risk` returns), found by the same fixed-step bisection and regula-falsi step
    (exportable: no data-dependent control flow), fp32, with the implicit-function-theorem backward
    (``dy/dp_i = -(CDF_k(y - d_i) - tau) / p(y)``, ``dy/dd_i = p_i k(y - d_i) / p(y)``, the density
    clipped as in :func:`l1_risk`).

    Args:
        prob: ``[B,N,H,W]`` probabilities (sanitised and renormalised as in :func:`l1_risk`).
        disp: sorted hypotheses ``[N]`` or ``[B,N,H,W]`` (e.g. full-resolution px).
        tau: the level, in ``(0, 1)``.
        sigma, kernel: the density's kernel (paper: Laplacian, 1.1 px).
        iters: halvings of the bracket (default :data:`QUANTILE_ITERS`).
        uniform: the hypotheses are uniformly spaced (shared or per pixel): with the Laplacian
            kernel the root in closed form instead (:func:`_quantile_root`).

    Returns:
        ``[B,H,W]`` fp32, in the unit of ``disp``; may lie outside ``[d_1, d_N]`` (the kernel's tails).
    """
    if not (isinstance(tau, (int, float)) and 0.0 < tau < 1.0):
        raise StereoRiskError(f"tau must be a number in (0, 1), got {tau!r}")
    _check_head_args(prob, iters, sigma, kernel)
    tau = float(tau)
    with torch.autocast(device_type=prob.device.type, enabled=False):
        if torch.is_grad_enabled() and (prob.requires_grad or disp.requires_grad):
            return _L1Risk.apply(prob, disp, float(sigma), 0.0, iters, kernel, "bisect", bool(uniform), 0.0, tau)
        p, d = _sanitize(prob, disp)
        return _quantile_root(p, _as_volume(d, p), tau, float(sigma), iters, kernel, bool(uniform))


def disparity_head(prob: Tensor, disp: Tensor, cfg, *, uniform: bool = True) -> Tensor:
    """The head a network config names (``cfg.head``: risk | huber | expectation, with its
    ``kernel``, ``sigma``, ``tol``, ``iters``, ``solver``, ``beta``): ``[B,N,h,w]`` -> ``[B,h,w]``.
    ``uniform``: the hypotheses are uniformly spaced (both Stereo Risk grids, the published networks' 1 px grid)."""
    if cfg.head == "expectation":
        return expectation(prob, disp)
    beta = float(cfg.beta) if cfg.head == "huber" else 0.0
    return l1_risk(prob, disp, sigma=cfg.sigma, tol=cfg.tol, iters=cfg.iters, kernel=cfg.kernel,
                   solver="bisect" if beta > 0 else cfg.solver, uniform=uniform, beta=beta)


def _abs_excess(a: Tensor, sigma: float, kernel: str) -> Tensor:
    """``phi(a) - a`` for ``a >= 0``: what the kernel adds to ``|a|`` (small and decaying, so
    differences of ``phi`` far from 0 lose nothing to cancellation)."""
    if kernel == "laplacian":
        return sigma * torch.exp(-a / sigma)
    z = a / sigma
    return sigma * math.sqrt(2.0 / math.pi) * torch.exp(-0.5 * z * z) - a * torch.special.erfc(z / math.sqrt(2.0))


def _abs_moment(t: Tensor, sigma: float, kernel: str) -> Tensor:
    """``phi(t) = E|t - X|`` for ``X`` drawn from the kernel centred at 0 (the antiderivative of ``c``)."""
    a = t.abs()
    return a + _abs_excess(a, sigma, kernel)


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
        raise StereoRiskError(f"prob must be [B,N,H,W], got shape {tuple(prob.shape)}")
    with torch.autocast(device_type=prob.device.type, enabled=False):
        p = prob.float()
        return (p * _as_volume(disp.float(), p)).sum(dim=1)
