"""Pad images to the network's multiple of 32 and crop predictions back (RAFT's InputPadder pattern)."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

from .model import PAD_MULTIPLE


class InputPadder:
    """Replicate-pad ``[B,C,H,W]`` tensors on the right and bottom to a multiple; never resizes.

    Right/bottom padding keeps the top-left origin, so pixel coordinates (and disparities) of the
    original image are unchanged.
    """

    def __init__(self, height: int, width: int, multiple: int = PAD_MULTIPLE) -> None:
        self.height, self.width = height, width
        self.pad_h = (-height) % multiple
        self.pad_w = (-width) % multiple

    def pad(self, *images: Tensor) -> list[Tensor]:
        """Pad each ``[B,C,H,W]`` image (float) with edge replication."""
        return [F.pad(x.float(), (0, self.pad_w, 0, self.pad_h), mode="replicate") for x in images]

    def unpad(self, x: Tensor) -> Tensor:
        """Crop ``[..., H_pad, W_pad]`` back to ``[..., H, W]`` with explicit slices (pad 0 is safe)."""
        return x[..., 0 : self.height, 0 : self.width]
