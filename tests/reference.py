"""Independent float64 references for the risk layer: direct minimisation of the risk F itself.

These never evaluate the derivative G that the library bisects on; they minimise
F(y) = sum_i p_i E|y - X_i| (X_i ~ kernel centred at d_i) with closed-form expectations.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import erf


def risk(y: np.ndarray, p: np.ndarray, d: np.ndarray, sigma: float, kernel: str) -> np.ndarray:
    """F(y) for y ``[P,K]`` candidates, p and d ``[P,N]``: ``[P,K]``."""
    t = np.abs(y[:, :, None] - d[:, None, :])
    if kernel == "laplacian":  # E|y - X|, X ~ Laplace(d, sigma)
        e = t + sigma * np.exp(-t / sigma)
    else:  # X ~ N(d, sigma^2)
        e = t * erf(t / (sigma * math.sqrt(2))) + sigma * math.sqrt(2 / math.pi) * np.exp(-0.5 * (t / sigma) ** 2)
    return (p[:, None, :] * e).sum(-1)


def minimise(p: np.ndarray, d: np.ndarray, sigma: float = 1.1, kernel: str = "laplacian") -> np.ndarray:
    """argmin_y F(y) per row of p ``[P,N]`` (d ``[P,N]`` or ``[N]``), float64, to ~1e-10 px."""
    p = np.asarray(p, np.float64)
    d = np.broadcast_to(np.asarray(d, np.float64), p.shape)
    lo, hi = d.min(1), d.max(1)
    # Dense grid (F is convex, so the best grid point brackets the minimum), then golden section.
    k = 2001
    grid = lo[:, None] + (hi - lo)[:, None] * np.linspace(0, 1, k)[None]
    j = risk(grid, p, d, sigma, kernel).argmin(1)
    step = (hi - lo) / (k - 1)
    a = np.maximum(grid[np.arange(len(j)), j] - step, lo)
    b = np.minimum(grid[np.arange(len(j)), j] + step, hi)
    g = (math.sqrt(5) - 1) / 2
    for _ in range(80):
        c1 = b - g * (b - a)
        c2 = a + g * (b - a)
        f1 = risk(c1[:, None], p, d, sigma, kernel)[:, 0]
        f2 = risk(c2[:, None], p, d, sigma, kernel)[:, 0]
        left = f1 < f2
        b = np.where(left, c2, b)
        a = np.where(left, a, c1)
    return 0.5 * (a + b)


def g_of(y: np.ndarray, p: np.ndarray, d: np.ndarray, sigma: float = 1.1) -> np.ndarray:
    """dF/dy by central differences of F (float64), for checking the adaptive stopping rule."""
    d = np.broadcast_to(np.asarray(d, np.float64), p.shape)
    h = 1e-5
    f = lambda v: risk(v[:, None], p, d, sigma, "laplacian")[:, 0]  # noqa: E731
    return (f(y + h) - f(y - h)) / (2 * h)


def density(x: np.ndarray, p: np.ndarray, d: np.ndarray, sigma: float, kernel: str) -> np.ndarray:
    """The interpolated density ``p(x) = sum_i p_i k(x - d_i)`` at points ``x`` ``[X]`` for one pixel."""
    t = x[:, None] - d[None, :]
    if kernel == "laplacian":
        k = np.exp(-np.abs(t) / sigma) / (2 * sigma)
    else:
        k = np.exp(-0.5 * (t / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))
    return k @ p


def minimise_huber(p: np.ndarray, d: np.ndarray, beta: float, sigma: float = 1.1, kernel: str = "laplacian",
                   step: float = 0.01) -> np.ndarray:
    """argmin_y of ``integral huber_beta(y - x) p(x) dx`` per row of ``p`` ``[P,N]``, float64, by
    quadrature of the density on a ``step``-px grid (no closed form, no derivative), then golden
    section. ``huber_beta(t) = t^2 / (2 beta)`` for ``|t| <= beta``, else ``|t| - beta / 2``."""
    p = np.asarray(p, np.float64)
    d = np.broadcast_to(np.asarray(d, np.float64), p.shape)
    out = np.empty(len(p))
    for r in range(len(p)):
        x = np.arange(d[r].min() - 30 * sigma, d[r].max() + 30 * sigma, step)
        w = density(x, p[r], d[r], sigma, kernel) * step

        def f(y: float) -> float:
            t = np.abs(y - x)
            return float(np.sum(w * np.where(t <= beta, 0.5 * t * t / beta, t - 0.5 * beta)))

        grid = np.linspace(d[r].min(), d[r].max(), 401)
        j = int(np.argmin([f(v) for v in grid]))
        a, b = grid[max(j - 1, 0)], grid[min(j + 1, len(grid) - 1)]
        g = (math.sqrt(5) - 1) / 2
        for _ in range(60):
            c1, c2 = b - g * (b - a), a + g * (b - a)
            if f(c1) < f(c2):
                b = c2
            else:
                a = c1
        out[r] = 0.5 * (a + b)
    return out
