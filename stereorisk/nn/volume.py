"""Concatenation cost volumes with fractional, per-pixel disparity shifts (one ``grid_sample``)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def concat_volume(left: Tensor, right: Tensor, disp: Tensor) -> Tensor:
    """Concatenate left features with right features shifted by every hypothesis.

    Args:
        left, right: ``[B,C,H,W]`` feature maps of one resolution.
        disp: hypotheses in pixels *of this resolution*, broadcastable to ``[B,N,H,W]``
            (``[1,N,1,1]`` for shared hypotheses, ``[B,N,H,W]`` per pixel); fractional values are
            bilinearly interpolated.

    Returns:
        ``[B, 2C, N, H, W]``. Where ``x - d`` falls left of the image both halves are zero, as in
        PSMNet's volume (the right view has no match there), fading linearly over the last pixel.
    """
    b, c, h, w = left.shape
    # Coordinates and sampling run in fp32 whatever the features' dtype: in fp16 a coordinate near
    # x = 1000 px has a resolution of 0.5 px, which would quantise every fractional hypothesis.
    disp = disp.float().expand(b, -1, h, w)
    n = disp.shape[1]
    # arange grids (not linspace) keep the graph exportable with symbolic H and W.
    xs = torch.arange(w, device=left.device, dtype=torch.float32).view(1, 1, 1, w)
    ys = torch.arange(h, device=left.device, dtype=torch.float32).view(1, 1, h, 1)
    x_src = xs - disp  # [B,N,H,W]
    # align_corners=True: -1 and +1 are the centres of the first and last pixel.
    gx = 2.0 * x_src / (w - 1) - 1.0  # w, h >= 2 (multiples of 32); no Python max(): it would freeze sizes in traced graphs
    gy = (2.0 * ys / (h - 1) - 1.0).expand_as(gx)
    grid = torch.stack([gx, gy], dim=-1).reshape(b, n * h, w, 2)
    warped = F.grid_sample(right.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    warped = warped.view(b, c, n, h, w).to(left.dtype)
    # PSMNet zeroes both halves where x - d < 0. With fractional hypotheses a hard (x - d >= 0) test
    # is discontinuous: a last-bit difference between runtimes flips it and moves the prediction.
    # The ramp clamp(x - d + 1, 0, 1) equals PSMNet's mask at integer shifts and is continuous, with
    # the same weight that bilinear sampling gives the last in-image pixel.
    valid = (x_src + 1.0).clamp(0.0, 1.0).unsqueeze(1).to(left.dtype)  # [B,1,N,H,W]
    return torch.cat([left.unsqueeze(2) * valid, warped * valid], dim=1)
