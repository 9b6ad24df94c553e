"""The exact L1-risk minimiser for the Laplacian kernel on a uniform grid of hypotheses (``solver
exact``) and the fast evaluation of ``G`` that the bisection uses there: prefix sums of the
probabilities times powers of ``r = exp(-D / sigma)``, in fp32, with the closed-form root on the one
interval where ``G`` changes sign. See :mod:`stereorisk.nn.risk` for the risk, ``G`` and the head."""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor


# --- Laplacian kernel on uniform grids: prefix sums in fp32 ------------------------------------
#
# With ``d_k = d_0 + k D``, ``r = exp(-D / sigma) <= 1`` and (for unnormalised p of mass M)
#   C_k = sum_{i<=k} p_i,   A_k = sum_{i<=k} p_i r^(k-i),   B_k = sum_{i>=k} p_i r^(i-k),
# G on [d_k, d_(k+1)] is, with u = exp(-(y - d_k) / sigma) in [r, 1],
#   M G(y) = (2 C_k - M) - A_k u + r B_(k+1) / u,   and at the node:  M G(d_k) = 2 C_k - M - A_k + r B_(k+1).
# Every term is a probability times a power of r in [0, 1]: nothing overflows and nothing cancels,
# so the sums hold in fp32 over any range (the older float64 form rescaled cumulative sums by
# exp(+-k D / sigma), which leaves fp32's range beyond ~88 sigma: 192 px at sigma 1.1 is 175).


def _grid(disp: Tensor, sigma: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(d0, D, a, r)`` of a uniform grid ``[1,N,1,1]`` or ``[B,N,H,W]``, each ``[.,1,.,.]``; ``a = D / sigma``."""
    d0 = disp[:, :1]
    step = (disp[:, 1:2] - d0).clamp_min(0.0)
    a = step / sigma
    return d0, step, a, torch.exp(-a)


def _is_shared(disp: Tensor) -> bool:
    """``[1,N,1,1]``: one grid for all pixels. The spatial sizes are tested first: for a per-pixel
    grid they settle it without a test on the batch size, which torch.export would otherwise freeze."""
    return disp.shape[2] == 1 and disp.shape[3] == 1 and disp.shape[0] == 1


def _powers(a: Tensor, steps: Tensor, mask: Tensor) -> Tensor:
    """``exp(-steps * a)`` where ``mask``, else 0 (``steps`` clamped so masked entries cannot overflow)."""
    return torch.where(mask, torch.exp(-steps.clamp_min(0.0) * a), torch.zeros((), dtype=a.dtype, device=a.device))


def _block_size(n: int, target: float) -> int:
    """A divisor of ``n`` near ``target`` (no padding copy), else ``ceil(target)``; at least 2."""
    divisors = [b for b in range(2, n + 1) if n % b == 0 and target / 2 <= b <= 2 * target]
    return min(divisors, key=lambda b: abs(b - target)) if divisors else max(2, math.ceil(target))


def _inside(a: Tensor, b: int) -> Tensor:
    """``[3b, b]``: rows ``k`` of C, A and B summed over one block of ``b`` hypotheses (column ``i``)."""
    m = torch.arange(b, device=a.device, dtype=a.dtype)
    diff = m.view(-1, 1) - m.view(1, -1)  # k - i
    lower, upper = diff >= 0, diff <= 0
    return torch.cat([lower.to(a.dtype), _powers(a, diff, lower), _powers(a, -diff, upper)])


def _left_mul(mat: Tensor, x: Tensor) -> Tensor:
    """``mat`` ``[K, N]`` times every ``x[i]`` ``[N, HW]`` of ``x`` ``[I, N, HW]``: ``[I, K, HW]``.

    ``bmm`` on an explicitly expanded ``mat``: ``torch.matmul`` broadcasts a 2-D left operand by a
    reshape that torch.export guards on ``I == 1``, freezing the batch size of a dynamic export.
    """
    return torch.bmm(mat.expand(x.shape[0], -1, -1), x)


def _blockwise(mat: Tensor, q: Tensor) -> Tensor:
    """``mat`` ``[K, b]`` applied to every block of ``q`` ``[B, nb, b, HW]``: ``[B, nb, K, HW]``."""
    bsz, nb, b, hw = q.shape
    return _left_mul(mat, q.reshape(bsz * nb, b, hw)).view(bsz, nb, mat.shape[0], hw)


class _Blocks:
    """A grid shared by all pixels, split into ``nb`` blocks of ``b`` hypotheses (default ``b ~ sqrt(N)``).

    One matmul with a fixed ``[3, b]`` matrix sums each block; fixed ``[nb, nb]`` matrices (a banded
    Toeplitz product, no loop) carry the sums across blocks: ``c_end``/``a_end`` are ``C``/``A`` at
    each block's last node, ``b_start`` is ``B`` at its first, all ``[B, nb, HW]``; ``mass`` ``[B,1,HW]``.
    ``incoming`` ``[B, nb, 3, HW]`` holds what each block receives from the others: ``C_(s-1)``,
    ``A_(s-1)`` (0 for the first block) and ``B_(e+1)`` (0 for the last).
    """

    def __init__(self, p: Tensor, a: Tensor, b: int | None = None) -> None:
        bsz, n, h, w = p.shape
        self.n, self.b = n, b or _block_size(n, math.sqrt(n))
        self.nb = nb = -(-n // self.b)
        b = self.b
        q = p.reshape(bsz, n, h * w)
        if nb * b != n:  # zero-probability hypotheses past the end change no sum
            q = torch.cat([q, q.new_zeros(bsz, nb * b - n, h * w)], dim=1)
        self.q = q.view(bsz, nb, b, h * w)
        self.a = a
        dt = p.dtype
        m = torch.arange(b, device=p.device, dtype=dt)
        ends = torch.stack([torch.ones_like(m), torch.exp(-(b - 1 - m) * a), torch.exp(-m * a)])  # [3, b]
        sums = _blockwise(ends, self.q)  # [B, nb, 3, HW]: mass, A at the block's end, B at its start
        j = torch.arange(nb, device=p.device, dtype=dt)
        jd = j.view(-1, 1) - j.view(1, -1)  # j - m
        self.c_end = _left_mul((jd >= 0).to(dt), sums[:, :, 0])
        self.a_end = _left_mul(_powers(a, b * jd, jd >= 0), sums[:, :, 1])
        self.b_start = _left_mul(_powers(a, -b * jd, jd <= 0), sums[:, :, 2])
        self.mass = self.c_end[:, -1:]
        zero = torch.zeros_like(self.mass)
        self.incoming = torch.stack([torch.cat([zero, self.c_end[:, :-1]], 1), torch.cat([zero, self.a_end[:, :-1]], 1),
                                     torch.cat([self.b_start[:, 1:], zero], 1)], 2)

    def node_matrix(self) -> Tensor:
        """``[3b, b + 3]``: a block's hypotheses and its ``incoming`` sums -> ``C``, ``A``, ``B`` at its nodes.

        ``C_(s+m) = C_(s-1) + local``, ``A_(s+m) = local + r^(m+1) A_(s-1)``, ``B_(s+m) = local + r^(b-m) B_(e+1)``.
        """
        b, a = self.b, self.a
        m = torch.arange(b, device=a.device, dtype=a.dtype)
        one, none = torch.ones_like(m), torch.zeros_like(m)
        carry = torch.cat([torch.stack([one, none, none], 1), torch.stack([none, torch.exp(-(m + 1) * a), none], 1),
                           torch.stack([none, none, torch.exp(-(b - m) * a)], 1)])  # [3b, 3]
        return torch.cat([_inside(a, b), carry], 1)

    def block_of_root(self, r: Tensor, level: Tensor | float = 0.0) -> Tensor:
        """Index ``j*`` ``[B,1,HW]`` of the block whose span ``[d_(s-1), d_e]`` holds the root of
        ``M G = level`` (``[B,1,HW]``: ``M`` times the target of :func:`_exact_root`)."""
        g_end = 2.0 * self.c_end - self.mass - self.a_end + r * self.incoming[:, :, 2]  # M G at every block's last node
        return (g_end <= level).sum(dim=1, keepdim=True).clamp_max(self.nb - 1)

    def nodes_in(self, j: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``C_k``, ``A_k``, ``B_(k+1)`` for the ``b + 1`` nodes ``k = s-1 .. e`` of block ``j`` ``[B,1,HW]``.

        Each ``[B, b+1, HW]``; the first row (``k = s - 1``, the previous block's end) is 0 for ``j = 0``.
        """
        b = self.b
        inc = self.incoming.gather(1, j.unsqueeze(2).expand(-1, -1, 3, -1))[:, 0]  # [B, 3, HW]
        qj = self.q.gather(1, j.unsqueeze(2).expand(-1, -1, b, -1))[:, 0]  # [B, b, HW]
        rows = _left_mul(self.node_matrix(), torch.cat([qj, inc], 1))  # [B, 3b, HW]
        return (torch.cat([inc[:, :1], rows[:, :b]], 1), torch.cat([inc[:, 1:2], rows[:, b:2 * b]], 1),
                torch.cat([rows[:, 2 * b:], inc[:, 2:]], 1))


def _scan_nodes(p: Tensor, r: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(C, A, B, M)`` at every node of per-pixel grids, ``[B,N,H,W]`` each (``M`` ``[B,1,H,W]``).

    The recurrences ``C_k = C_(k-1) + p_k``, ``A_k = p_k + r A_(k-1)``, ``B_k = p_k + r B_(k+1)`` as
    an elementwise scan: the refined stage has few hypotheses, each with its own spacing ``r``.
    """
    qs = p.unbind(1)
    r0 = r[:, 0]
    c, aa, bb = [qs[0]], [qs[0]], [qs[-1]]
    for k in range(1, len(qs)):
        c.append(c[-1] + qs[k])
        aa.append(torch.addcmul(qs[k], r0, aa[-1]))
    for k in range(len(qs) - 2, -1, -1):
        bb.append(torch.addcmul(qs[k], r0, bb[-1]))
    return torch.stack(c, 1), torch.stack(aa, 1), torch.stack(bb[::-1], 1), c[-1].unsqueeze(1)


def _node_sums(p: Tensor, disp: Tensor, r: Tensor, a: Tensor) -> Callable[[Tensor], tuple[Tensor, Tensor, Tensor]]:
    """``k -> (C_k, A_k, B_(k+1))`` for node indices ``k`` ``[B,1,H,W]`` (int64, ``<= N-2``), each ``[B,1,H,W]``.

    Shared grids: one batched matmul per block of ``b`` hypotheses gives every node's sums, the
    block's incoming sums (:class:`_Blocks`) entering as three extra input rows, so no further
    volume-sized addition is made; the nodes are then gathered where the blocks lay them out.
    Per-pixel grids: :func:`_scan_nodes` and gathers.
    """
    bsz, n, h, w = p.shape
    if not _is_shared(disp):
        c, aa, bb, _ = _scan_nodes(p, r)
        return lambda k: (c.gather(1, k), aa.gather(1, k), bb.gather(1, k + 1))
    blk = _Blocks(p, a.reshape(()))
    b, nb = blk.b, blk.nb
    rows = _blockwise(blk.node_matrix(), torch.cat([blk.q, blk.incoming], 2))
    rows = rows.view(bsz, nb * 3 * b, h * w)  # block j: C rows, then A rows, then B rows

    def at(k: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        kf = k.view(bsz, 1, h * w)
        j = torch.div(kf, b, rounding_mode="floor")
        base = kf + j * (2 * b)  # j * 3b + m
        k1 = kf + 1
        base1 = k1 + torch.div(k1, b, rounding_mode="floor") * (2 * b)
        return tuple(rows.gather(1, i).view(bsz, 1, h, w) for i in (base, base + b, base1 + 2 * b))

    return at


def _interval_root(c: Tensor, a: Tensor, b_next: Tensor, lin: Tensor, r: Tensor) -> Tensor:
    """``u`` in ``[r, 1]`` solving ``A u^2 - lin u - r B = 0`` (``M G = target M`` on one interval,
    ``lin = 2C - M - target M``).

    The positive root in the form without cancellation for either sign of ``lin``.
    """
    rr = r.expand_as(c)
    sq = torch.sqrt(lin * lin + 4.0 * a * rr * b_next)
    tiny = torch.finfo(c.dtype).tiny
    u = torch.where(lin >= 0, (lin + sq) / (2.0 * a).clamp_min(tiny), 2.0 * rr * b_next / (sq - lin).clamp_min(tiny))
    return torch.minimum(torch.maximum(u, rr), torch.ones_like(u))


def exact_minimiser(p: Tensor, disp: Tensor, sigma: float) -> Tensor:
    """Closed-form minimiser for the Laplacian kernel on a uniform grid (shared or per pixel); ``[B,H,W]``.

    ``p`` ``[B,N,H,W]`` non-negative, not necessarily normalised (a pixel without mass gets the
    middle of its range, the median of a uniform distribution); ``disp`` ``[1,N,1,1]`` or
    ``[B,N,H,W]``, uniformly spaced per pixel, ``N >= 2``.

    ``G(d_k)`` is non-decreasing in ``k``, so the root lies in the interval ``[d_k*, d_(k*+1)]`` with
    ``G(d_k*) <= 0 < G(d_(k*+1))``, where ``G = 0`` is a quadratic in ``u = exp(-(y - d_k*) / sigma)``
    (:func:`_interval_root`) and ``y = d_k* - sigma ln u``. A shared grid finds ``k*`` in two levels
    (the block from block sums, then the node inside that block from its ``b`` hypotheses), so the
    volume is read about once; a per-pixel grid counts the nodes with ``G <= 0``. fp32 throughout,
    standard ops only (matmul, gather), so every runtime runs the exported graph.
    """
    return _exact_root(p, disp, sigma, 0.0)


def exact_quantile(p: Tensor, disp: Tensor, sigma: float, tau: float) -> Tensor:
    """Closed-form ``tau``-quantile ``[B,H,W]`` of the density ``sum_i p_i k(x - d_i)`` (Laplacian
    kernel, uniform grid, ``p`` normalised, ``0 < tau < 1``): the root of ``G = 2 tau - 1`` found as
    :func:`exact_minimiser` finds ``G = 0``, plus the two tails, where unlike the median the root
    may lie: below ``d_0`` every hypothesis is above ``y``, ``G(y) = B_0 e^((y - d_0) / sigma) - 1``;
    above ``d_(N-1)``, ``G(y) = 1 - A_(N-1) e^(-(y - d_(N-1)) / sigma)``; both invert in closed form.

    The interval outputs used a bisection with a pass over all hypotheses per step instead: on the
    ``fast`` network's 192 hypotheses at 1/4 resolution the whole network took 999 ms with its two
    quantiles so found against 403 ms without them (onnxruntime, 384x1248, 2-core AMD EPYC Zen 5;
    ``docs/benchmark.md``). The same values to 1e-4 px (``tests/test_quantile.py``)."""
    return _exact_root(p, disp, sigma, 2.0 * float(tau) - 1.0)


def _exact_root(p: Tensor, disp: Tensor, sigma: float, target: float) -> Tensor:
    """The root of ``G(y) = target`` (:func:`exact_minimiser` at 0, :func:`exact_quantile` otherwise)."""
    bsz, n, h, w = p.shape
    d0, step, a, r = _grid(disp, sigma)
    if _is_shared(disp):
        blk = _Blocks(p, a.reshape(()))
        r = r.reshape(1, 1, 1)
        mass = blk.mass
        level = target * mass if target else 0.0  # M target; a literal 0 keeps the median's graph as it was
        j = blk.block_of_root(r, level)
        c, aa, bn = blk.nodes_in(j)  # nodes s-1 .. e
        g = 2.0 * c[:, 1:] - mass - aa[:, 1:] + r * bn[:, 1:]  # M G at s .. e
        k = j * blk.b - 1 + (g <= level).sum(dim=1, keepdim=True)  # G(d_k) <= target < G(d_(k+1))
        k = k.clamp(0, n - 2)
        t = k - (j * blk.b - 1)
        ck, ak, bk = c.gather(1, t), aa.gather(1, t), bn.gather(1, t)
        pad = blk.nb * blk.b - n  # zero-probability nodes past the end: A there is A_(N-1) r^pad
        b0, a_last = blk.b_start[:, :1], blk.a_end[:, -1:] * torch.exp(pad * a.reshape(()))
        k, ck, ak, bk, mass, b0, a_last = (x.view(bsz, 1, h, w) for x in (k, ck, ak, bk, mass, b0, a_last))
        r = r.view(1, 1, 1, 1)
    else:
        c, aa, bb, mass = _scan_nodes(p, r)
        level = target * mass if target else 0.0
        g = 2.0 * c[:, :-1] - mass - aa[:, :-1] + r * bb[:, 1:]  # M G at nodes 0 .. N-2
        k = ((g <= level).sum(dim=1, keepdim=True) - 1).clamp(0, n - 2)
        ck, ak, bk = c.gather(1, k), aa.gather(1, k), bb.gather(1, k + 1)
        b0, a_last = bb[:, :1], aa[:, -1:]
    lin = 2.0 * ck - mass
    u = _interval_root(ck, ak, bk, lin - target * mass if target else lin, r)
    y = d0 + k.to(p.dtype) * step - sigma * torch.log(u)
    if target:  # the median's root is always inside [d_0, d_(N-1)]: G(d_0) <= 0 <= G(d_(N-1))
        y = _tails(b0, a_last, d0 + (n - 1) * step, d0, mass, y, sigma, target)
    middle = d0 + 0.5 * (n - 1) * step
    return torch.where(mass > 0, y, middle)[:, 0]


def _tails(b0: Tensor, a_last: Tensor, top: Tensor, d0: Tensor, mass: Tensor, y: Tensor, sigma: float,
           target: float) -> Tensor:
    """``y`` ``[B,1,H,W]`` (a root inside the grid) replaced by the tail's closed-form root where
    ``G(d_0) > target`` (below the grid) or ``G(d_(N-1)) < target`` (above it). ``b0`` is
    ``B_0 = sum p_i r^i`` and ``a_last`` is ``A_(N-1) = sum p_i r^(N-1-i)``, ``[B,1,H,W]``, from the
    node sums the root was found with (no further pass over the volume); ``top`` is ``d_(N-1)``."""
    tiny = torch.finfo(b0.dtype).tiny
    below = d0 + sigma * torch.log((1.0 + target) * mass / b0.clamp_min(tiny))
    above = top + sigma * torch.log(a_last.clamp_min(tiny) / ((1.0 - target) * mass).clamp_min(tiny))
    y = torch.where(b0 > (1.0 + target) * mass, below, y)  # G(d_0) = B_0 / M - 1 > target
    return torch.where(a_last > (1.0 - target) * mass, above, y)  # G(d_(N-1)) = 1 - A_(N-1) / M < target


def fast_g(p: Tensor, disp: Tensor, sigma: float) -> Callable[[Tensor], Tensor]:
    """``y -> G(y)`` from prefix sums (uniform grid, Laplacian kernel, ``p`` normalised): three
    gathers and a few elementwise ops on ``[B,H,W]`` per call instead of a pass over all hypotheses.

    Every node's sums are made once (:func:`_node_sums`). Keeping only block-level sums and
    gathering each call's block instead was measured slower on this CPU.
    """
    n = p.shape[1]
    d0, step, a, r = _grid(disp, sigma)
    at = _node_sums(p, disp, r, a)
    safe = torch.where(step > 0, step, torch.ones_like(step))

    def g(y: Tensor) -> Tensor:
        yv = y.unsqueeze(1)
        k = torch.floor((yv - d0) / safe).clamp(0, n - 2).to(torch.int64)  # the interval holding y
        u = torch.exp(-(yv - (d0 + k.to(y.dtype) * step)) / sigma)
        ck, ak, bk = at(k)
        return (2.0 * ck - 1.0 - ak * u + r * bk / u)[:, 0]

    return g


__all__ = ["exact_minimiser", "exact_quantile", "fast_g"]
