"""The training loss: smooth L1 on the coarse and refined outputs over supervised pixels."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

if TYPE_CHECKING:
    from stereorisk.train.recipes import Recipe


def training_mask(gt: torch.Tensor, valid: torch.Tensor, max_disp: float) -> torch.Tensor:
    """Pixels that supervise: ground truth present and ``0 < gt < max_disp``."""
    return valid & (gt > 0) & (gt < max_disp)


def stereo_loss(out: dict[str, torch.Tensor], gt: torch.Tensor, mask: torch.Tensor, recipe: Recipe) -> tuple[torch.Tensor, dict[str, float]]:
    """``coarse_weight * smoothL1(coarse) + refined_weight * smoothL1(refined)`` (beta 1) over ``mask``
    (a one-stage network, ``fast``, has no ``coarse`` output: its loss is the refined term)."""
    if not mask.any():  # keep the graph (DDP needs every rank to backward)
        zero = sum(v.sum() for v in out.values()) * 0.0
        return zero, {"loss": 0.0, "loss_coarse": 0.0, "loss_refined": 0.0}
    lr = F.smooth_l1_loss(out["refined"][mask], gt[mask], beta=1.0)
    lc = F.smooth_l1_loss(out["coarse"][mask], gt[mask], beta=1.0) if "coarse" in out else lr.new_zeros(())
    loss = recipe.coarse_weight * lc + recipe.refined_weight * lr
    return loss, {"loss": loss.item(), "loss_coarse": lc.item(), "loss_refined": lr.item()}
