"""Frozen ImageNet features for the cost volumes (GraftNet, Liu et al. CVPR 2022: features learned on
real images at scale carry over to real pairs better than features learned on synthetic scenes).

:class:`FrozenLite0` is EfficientNet-Lite0's stem and first three stages (to 1/8 resolution), with
ImageNet weights, never trained: no gradient, batch norms always in eval mode (their running
statistics are ImageNet's). :class:`Adaptor` is the small trainable part that turns those maps into
the cascade's 1/4 and 1/2 resolution matching features (GraftNet's "feature adaptor").
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stereorisk.errors import StereoRiskError
from stereorisk.nn.efficientnet import BN_EPS, SameConv2d, lite0_blocks, lite0_state_dict
from stereorisk.nn.layers import BasicConv

# Widths of the frozen maps at 1/2, 1/4 and 1/8 resolution (Lite0's stages 1-3).
LITE0_WIDTHS = (16, 24, 40)


class FrozenLite0(nn.Module):
    """``[B,3,H,W]`` ImageNet-normalised RGB (H, W multiples of 8) -> ``(b2, b4, b8)``:
    ``[B,16,H/2,W/2]``, ``[B,24,H/4,W/4]``, ``[B,40,H/8,W/8]``.

    Its parameters never train (``requires_grad`` False: with an input that needs no gradient either,
    autograd records nothing here);
    ``train()`` leaves it in eval mode so batch norms keep ImageNet's statistics."""

    def __init__(self) -> None:
        super().__init__()
        self._conv_stem = SameConv2d(3, 32, 3, 2)
        self._bn0 = nn.BatchNorm2d(32, eps=BN_EPS)
        self._blocks, self.ends = lite0_blocks(last_stage=3)
        for p in self.parameters():
            p.requires_grad_(False)
        super().train(False)

    def train(self, mode: bool = True) -> "FrozenLite0":
        return super().train(False)  # frozen: eval-mode batch norms whatever the network's mode

    def load_imagenet(self, path=None) -> None:
        """Load the ImageNet weights (:func:`~stereorisk.nn.efficientnet.lite0_state_dict`): every
        tensor this truncated network has, strictly; the classifier's later stages are not used."""
        state = lite0_state_dict(path)
        mine = self.state_dict()
        missing = sorted(set(mine) - set(state))
        if missing:
            raise StereoRiskError(f"the EfficientNet-Lite0 weights lack {len(missing)} tensors ({missing[0]} ...)")
        self.load_state_dict({k: state[k] for k in mine}, strict=True)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        # No autograd graph is built here without a no_grad block: neither the frozen parameters nor
        # the input image require gradients (and torch.export would record a grad-mode switch).
        y = F.relu6(self._bn0(self._conv_stem(x)))
        out = []
        for i, block in enumerate(self._blocks):
            y = block(y)
            if i in self.ends:
                out.append(y)
        return out[0], out[1], out[2]


class Adaptor(nn.Module):
    """Trainable adaptor: frozen ``(b2, b4, b8)`` -> ``(f4, f2)``, ``[B,coarse,H/4,W/4]`` and
    ``[B,fine,H/2,W/2]``, the widths of the cascade's feature maps.

    1/4: the 1/4 map and the upsampled 1/8 map, two 3x3 conv-BN-ReLU, a linear 1x1 conv. 1/2: the
    1/2 map and the upsampled 1/4 hidden map, one 3x3 conv-BN-ReLU, a linear 3x3 conv (the last
    feature layers are linear, as in :class:`~stereorisk.nn.features.FeatureExtractor`).
    ``zero_out``: the two output convolutions start at zero, so an adaptor added to trained
    features (``features="lite0+resnet"``) starts as the network without it."""

    def __init__(self, coarse: int, fine: int, hidden: int, *, zero_out: bool = False) -> None:
        super().__init__()
        w2, w4, w8 = LITE0_WIDTHS
        self.quarter = nn.Sequential(BasicConv(w4 + w8, hidden), BasicConv(hidden, hidden))
        self.out4 = nn.Conv2d(hidden, coarse, 1, bias=False)
        self.at_half = BasicConv(w2 + hidden, hidden)
        self.out2 = nn.Conv2d(hidden, fine, 3, padding=1, bias=False)
        self.zero_out = zero_out

    def reset_outputs(self) -> None:
        """Zero the output convolutions (``zero_out``): called after the network's own initialisation."""
        if self.zero_out:
            nn.init.zeros_(self.out4.weight)
            nn.init.zeros_(self.out2.weight)

    def forward(self, b2: Tensor, b4: Tensor, b8: Tensor) -> tuple[Tensor, Tensor]:
        h4 = self.quarter(torch.cat([b4, F.interpolate(b8, scale_factor=2.0, mode="bilinear", align_corners=False)], 1))
        up = F.interpolate(h4, scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.out4(h4), self.out2(self.at_half(torch.cat([b2, up], 1)))
