"""Distillation (issue 56): a frozen cascade's coarse distribution as a soft target for the ``fast``
network's distribution over its 1-px hypotheses.

Why the coarse stage: on held-out synthetic scenes (12 of seed 2028, 256x512; `training/README.md`) the shipped cascade's
1/4-resolution coarse stage alone, its 48 hypotheses aggregated by 3-D hourglasses, has an EPE of
4.64 px and 12.8 % bad-2 where the fast network, at the same resolution with a 2-D U-Net, has
10.0 px and 29.5 % (on photo pairs 4.17 / 15.4 % against 4.21 / 18.3 %). Its distribution is at the
fast network's resolution (1/4), so it is a target at every pixel (occluded ones included, where
the ground truth says nothing), as soft targets are in knowledge distillation (Hinton et al. 2015).

The two are compared at the teacher's resolution: the student's mass at each 1-px hypothesis is
shared between the two teacher hypotheses around it by linear interpolation (``pool_matrix``: a
partition of unity, so the pooled student is a distribution with the student's mean inside the
teacher's span), and the
term is ``KL(teacher || pooled student)`` per pixel, averaged over the pixels, in nats. (Spread onto
the 1-px grid instead, the teacher's mass sits on every fourth point, a shape the student's
interpolated logits cannot take: a KL that no student reaches.) A checkpoint names its teacher in
its recipe (``teacher``, a path); the teacher loads weights-only and never trains.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import torch
from torch import Tensor

from stereorisk.errors import StereoRiskError
from stereorisk.nn.checkpoint import model_from_checkpoint


def pool_matrix(hypotheses: Tensor, bins: int) -> Tensor:
    """``[N, bins]``: column ``j`` shares the 1-px hypothesis ``j`` (px) between the two of the uniform
    ``hypotheses`` ``[N]`` (px, ascending) around it, by linear interpolation; a point outside their
    span goes to the nearest end. Columns sum to 1, and ``sum_i d_i P[i, j] = j`` inside the span."""
    d = hypotheses.double()
    step = float(d[1] - d[0])
    j = torch.arange(bins, dtype=torch.float64).clamp(float(d[0]), float(d[-1]))
    return (1.0 - (j.view(1, -1) - d.view(-1, 1)).abs() / step).clamp_min(0.0).float()


def kl_per_pixel(target: Tensor, q: Tensor) -> Tensor:
    """``KL(target || q)`` ``[B,h,w]`` (nats) of distributions over dim 1, both ``[B,K,h,w]``;
    ``0 log 0 = 0``, and ``q`` is floored at 1e-12 so that a target mass where ``q`` underflowed
    costs a large but finite amount."""
    t = target.float()
    return (torch.xlogy(t, t) - t * torch.log(q.float().clamp_min(1e-12))).sum(1)


class Teacher:
    """A frozen cascade checkpoint (``model_from_checkpoint``: weights only) whose coarse stage
    supplies :meth:`targets` for a student of ``max_disp`` 1-px hypotheses, compared by :meth:`add_term`."""

    def __init__(self, path: str | Path, student, device: torch.device) -> None:
        if "log_probability" not in getattr(student, "distillable_outputs", ()):
            raise StereoRiskError(f"`teacher`: a {type(student).__name__} student gives no distribution over 1-px "
                                  "hypotheses to distil into; distillation trains the fast presets (fast, fast-filter)")
        model, _ = model_from_checkpoint(path)
        if not hasattr(model, "coarse_probabilities"):
            raise StereoRiskError(f"`teacher` {path}: a {type(model).__name__} network has no coarse stage to distil; "
                                  "give a cascade checkpoint such as stereorisk/models/default.pt")
        if float(model.cfg.max_disp) != float(student.cfg.max_disp):
            raise StereoRiskError(f"`teacher` {path} covers 0-{model.cfg.max_disp:g} px, the student "
                                  f"0-{student.cfg.max_disp:g} px; they must match")
        self.model = model.to(device).eval().requires_grad_(False)
        self.pool = pool_matrix(model.coarse_hypotheses(), int(student.cfg.max_disp)).to(device)

    @torch.no_grad()
    def targets(self, left: Tensor, right: Tensor) -> Tensor:
        """``[B, N, H/4, W/4]``: the teacher's coarse distribution over its ``N`` hypotheses (fp32)."""
        prob4, _ = self.model.coarse_probabilities(left.float(), right.float())
        return prob4

    def pooled(self, log_probability: Tensor) -> Tensor:
        """The student's ``[B, max_disp, h, w]`` log-distribution pooled onto the teacher's ``N``
        hypotheses: ``[B, N, h, w]``, a distribution (:func:`pool_matrix`)."""
        return torch.einsum("ij,bjhw->bihw", self.pool, log_probability.float().exp())

    def add_term(self, loss: Tensor, terms: dict[str, float], out: dict[str, Tensor], left: Tensor, right: Tensor,
                 weight: float) -> tuple[Tensor, dict[str, float]]:
        """``loss + weight * mean KL`` and ``terms`` with ``loss`` and ``loss_distill`` (nats) updated."""
        kl = kl_per_pixel(self.targets(left, right), self.pooled(out["log_probability"])).mean()
        total = loss + weight * kl
        return total, {**terms, "loss": float(total.detach()), "loss_distill": float(kl.detach())}


def teacher_for(recipe, student, device: torch.device):
    """``(Teacher or None, recipe)``: the recipe's :class:`Teacher` and the recipe with the teacher
    file's SHA-256 pinned (``teacher_sha256``), so that a run resumed with another file there (a
    newer shipped model, say) is refused instead of distilling two teachers; ``(None, recipe)``
    where it names none or weighs it 0 (``distill_weight`` 0: the control run of an ablation)."""
    if not recipe.teacher or not recipe.distill_weight:
        return None, recipe
    path = Path(recipe.teacher)
    if not path.is_file():
        raise StereoRiskError(f"`teacher` {path}: no such file; give the cascade checkpoint to distil "
                              "(stereorisk/models/default.pt ships one)")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    if recipe.teacher_sha256 and recipe.teacher_sha256 != digest:
        raise StereoRiskError(f"`teacher` {path} is not the file this run began with (SHA-256 {digest[:12]}..., the "
                              f"run's {recipe.teacher_sha256[:12]}...); put that file back there or start a new run")
    return Teacher(path, student, device), dataclasses.replace(recipe, teacher_sha256=digest)


__all__ = ["Teacher", "kl_per_pixel", "pool_matrix", "teacher_for"]
