"""Shared feature extractor (appendix table "Network structure for feature extraction"), and where
``features`` asks for it, the frozen ImageNet backbone with its adaptor (:mod:`stereorisk.nn.backbone`)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stereorisk.config import ModelConfig
from stereorisk.nn.backbone import Adaptor, FrozenLite0
from stereorisk.nn.layers import BasicBlock, BasicConv


def _stage(cin: int, cout: int, blocks: int, *, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    layers = [BasicBlock(cin, cout, stride=stride, dilation=dilation)]
    layers += [BasicBlock(cout, cout, dilation=dilation) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class SpatialPyramidPooling(nn.Module):
    """Average-pool branches, each a 3x3 conv and bilinear upsampling back to the input size.

    Pools use ``ceil_mode=True``: a map smaller than a pool (small crops) gives one cell averaging
    the whole map instead of an error, and partial windows at the border average valid pixels only.
    """

    def __init__(self, cin: int, cout: int, pools: tuple[int, ...]) -> None:
        super().__init__()
        self.pools = tuple(pools)
        self.branches = nn.ModuleList(BasicConv(cin, cout) for _ in self.pools)

    def forward(self, x: Tensor) -> list[Tensor]:
        size = x.shape[-2:]
        out = []
        for pool, conv in zip(self.pools, self.branches):
            y = conv(F.avg_pool2d(x, pool, stride=pool, ceil_mode=True))
            out.append(F.interpolate(y, size=size, mode="bilinear", align_corners=False))
        return out


class FeatureExtractor(nn.Module):
    """Returns ``(f4, f2)``: ``[B, coarse_features, H/4, W/4]`` and ``[B, fine_features, H/2, W/2]``.

    Input: ImageNet-normalised images ``[B,3,H,W]``. By ``cfg.features``: ``resnet``, the paper's
    trainable ResNet + SPP; ``lite0``, frozen EfficientNet-Lite0 stages through a trainable adaptor
    (GraftNet's recipe); ``lite0+resnet``, the sum of both, the adaptor's outputs starting at zero
    so that a ``resnet`` network's weights start it as that network.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.has_backbone = "lite0" in cfg.features  # frozen Lite0 stages + adaptor
        self.has_resnet = "resnet" in cfg.features  # the paper's trainable ResNet + SPP
        if self.has_backbone:
            self.backbone = FrozenLite0()
            self.adaptor = Adaptor(cfg.coarse_features, cfg.fine_features, cfg.adaptor_channels,
                                   zero_out=self.has_resnet)
        if self.has_resnet:
            self._build_resnet(cfg)

    def _build_resnet(self, cfg: ModelConfig) -> None:
        s = cfg.stem_channels
        c1, c2, c3, c4 = cfg.stage_channels
        b1, b2, b3, b4 = cfg.stage_blocks
        # Where the ResNet downsamples: the paper's text says "before the first and third stages", its
        # table puts Stage-1 at 1/2 and Stage-2 already at 1/4, i.e. before the first and *second*
        # stages (as PSMNet's layer2 does). The code follows the table: its resolutions are the ones
        # the volumes and fusions are specified at.
        self.stem = nn.Sequential(BasicConv(3, s), BasicConv(s, s), BasicConv(s, s, stride=2))
        self.stage1 = _stage(s, c1, b1)
        self.stage2 = _stage(c1, c2, b2, stride=2)
        self.stage3 = _stage(c2, c3, b3)
        self.stage4 = _stage(c3, c4, b4, dilation=2)
        self.spp = SpatialPyramidPooling(c4, cfg.spp_channels, cfg.spp_pools)
        concat = c2 + c4 + cfg.spp_channels * len(cfg.spp_pools)
        self.fusion1 = nn.Sequential(
            BasicConv(concat, cfg.fusion_channels),
            nn.Conv2d(cfg.fusion_channels, cfg.coarse_features, 1, bias=False),
        )
        # Up-1 + Add[Stage-1]: the 1/4 map is added to Stage-1's output, so widths must match.
        self.lift = (
            nn.Identity() if cfg.coarse_features == c1 else nn.Conv2d(cfg.coarse_features, c1, 1, bias=False)
        )
        # Fusion-2 is a bare 3x3 convolution (no BN, no ReLU): the table lists only "3x3, 16", and its
        # output feeds the refined cost volume directly, where a ReLU would zero half of every feature
        # (GwcNet's and PSMNet's last feature layers are likewise linear). Our reading; the paper is silent.
        self.fusion2 = BasicConv(c1, cfg.fine_features, relu=False, bn=False)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        if not self.has_resnet:
            return self.adaptor(*self.backbone(x))
        f4, f2 = self._resnet(x)
        if self.has_backbone:
            a4, a2 = self.adaptor(*self.backbone(x))
            f4, f2 = f4 + a4, f2 + a2
        return f4, f2

    def _resnet(self, x: Tensor) -> tuple[Tensor, Tensor]:
        s1 = self.stage1(self.stem(x))
        s2 = self.stage2(s1)
        s4 = self.stage4(self.stage3(s2))
        f4 = self.fusion1(torch.cat([s2, s4, *self.spp(s4)], dim=1))
        up = F.interpolate(self.lift(f4), scale_factor=2.0, mode="nearest")
        f2 = self.fusion2(s1 + up)
        return f4, f2
