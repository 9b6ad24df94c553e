"""GwcNet (Guo et al., CVPR 2019), ``gwcnet-g`` and ``gwcnet-gc``, laid out so that the official
checkpoints (xy-guo/GwcNet) load as they are, plus the parts ACVNet shares with it.

Why the module nesting looks the way it does: a checkpoint's keys are the module paths of the
network that wrote it (``feature_extraction.layer2.0.conv1.0.0.weight``), so every container
here reproduces the official one's position: a conv+BN pair is an ``nn.Sequential`` (``.0`` conv,
``.1`` BN), a conv+BN+ReLU stage a Sequential around it, and the training-only classifiers stay
(their weights are in every checkpoint) though inference uses only the last. The arithmetic is the
official code's too: integer-shift volumes, zero padding outside the image, trilinear upsampling of
the last cost to full resolution (``align_corners=False``), softmax over ``max_disp`` planes. What
differs is only the disparity head, which :class:`CostVolumeNet` lets a user swap
(:class:`~stereorisk.config.ArchConfig`): ``expectation`` (the official soft-argmin) or the L1 risk.

Inputs are the runtime's (0-255 RGB); the official ImageNet normalisation happens inside.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stereorisk.config import ArchConfig
from stereorisk.nn.model import StereoNet  # ImageNet statistics inside forward, as the official loaders' Normalize
from stereorisk.nn.risk import disparity_head


def conv_bn(cin: int, cout: int, kernel: int, stride: int, pad: int, dilation: int = 1, *, is_3d: bool = False) -> nn.Sequential:
    """Conv (no bias) + BatchNorm as ``Sequential(conv, bn)``; 2-D padding is ``dilation`` when dilated
    (the official ``convbn``), 3-D convs are never dilated."""
    if is_3d:
        return nn.Sequential(nn.Conv3d(cin, cout, kernel, stride=stride, padding=pad, bias=False), nn.BatchNorm3d(cout))
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride=stride, padding=dilation if dilation > 1 else pad,
                                   dilation=dilation, bias=False), nn.BatchNorm2d(cout))


def conv_bn_relu(cin: int, cout: int, kernel: int = 3, stride: int = 1, pad: int = 1, *, is_3d: bool = True) -> nn.Sequential:
    """``Sequential(conv_bn, ReLU)``: one stage of the official 3-D stacks (keys ``.0.0``, ``.0.1``)."""
    return nn.Sequential(conv_bn(cin, cout, kernel, stride, pad, is_3d=is_3d), nn.ReLU(inplace=True))


class ResBlock(nn.Module):
    """PSMNet's residual block: ``conv2(conv1(x)) + downsample(x)``, no ReLU after the sum."""

    def __init__(self, cin: int, cout: int, stride: int, dilation: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(conv_bn(cin, cout, 3, stride, 1, dilation), nn.ReLU(inplace=True))
        self.conv2 = conv_bn(cout, cout, 3, 1, 1, dilation)
        self.downsample = (nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout))
                           if stride != 1 or cin != cout else None)

    def forward(self, x: Tensor) -> Tensor:
        out = self.conv2(self.conv1(x))
        return out + (self.downsample(x) if self.downsample is not None else x)


class FeatureExtraction(nn.Module):
    """PSMNet's ResNet without SPP: ``[B,3,H,W]`` -> 320 channels at 1/4 (layers 2, 3, 4 concatenated);
    with ``concat_channels`` also ``lastconv``'s narrow features for a concatenation volume."""

    def __init__(self, concat_channels: int = 0) -> None:
        super().__init__()
        self.firstconv = nn.Sequential(conv_bn(3, 32, 3, 2, 1), nn.ReLU(inplace=True), conv_bn(32, 32, 3, 1, 1),
                                       nn.ReLU(inplace=True), conv_bn(32, 32, 3, 1, 1), nn.ReLU(inplace=True))
        widths = {"layer1": (32, 32, 3, 1, 1), "layer2": (32, 64, 16, 2, 1), "layer3": (64, 128, 3, 1, 1),
                  "layer4": (128, 128, 3, 1, 2)}  # cin, cout, blocks, stride, dilation
        for name, (cin, cout, blocks, stride, dilation) in widths.items():
            self.add_module(name, nn.Sequential(ResBlock(cin, cout, stride, dilation),
                                                *(ResBlock(cout, cout, 1, dilation) for _ in range(blocks - 1))))
        if concat_channels:
            self.lastconv = nn.Sequential(conv_bn(320, 128, 3, 1, 1), nn.ReLU(inplace=True),
                                          nn.Conv2d(128, concat_channels, 1, bias=False))

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        x = self.layer1(self.firstconv(x))
        l2 = self.layer2(x)
        l3 = self.layer3(l2)
        gwc = torch.cat((l2, l3, self.layer4(l3)), dim=1)
        return {"gwc": gwc, **({"concat": self.lastconv(gwc)} if hasattr(self, "lastconv") else {})}


class Hourglass(nn.Module):
    """The GwcNet hourglass (1/4 -> 1/16 -> 1/4 of the volume), optionally with ACVNet's attention at
    its 1/16 bottleneck (``attention``: a module applied to conv4's output, registered as
    ``attention_block``)."""

    def __init__(self, c: int, attention: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = conv_bn_relu(c, 2 * c, 3, 2, 1)
        self.conv2 = conv_bn_relu(2 * c, 2 * c, 3, 1, 1)
        self.conv3 = conv_bn_relu(2 * c, 4 * c, 3, 2, 1)
        self.conv4 = conv_bn_relu(4 * c, 4 * c, 3, 1, 1)
        if attention is not None:
            self.attention_block = attention
        # kernel 3, padding 1, output_padding 1: exactly doubles each side
        self.conv5 = nn.Sequential(nn.ConvTranspose3d(4 * c, 2 * c, 3, padding=1, output_padding=1, stride=2, bias=False),
                                   nn.BatchNorm3d(2 * c))
        self.conv6 = nn.Sequential(nn.ConvTranspose3d(2 * c, c, 3, padding=1, output_padding=1, stride=2, bias=False),
                                   nn.BatchNorm3d(c))
        self.redir1 = conv_bn(c, c, 1, 1, 0, is_3d=True)
        self.redir2 = conv_bn(2 * c, 2 * c, 1, 1, 0, is_3d=True)

    def forward(self, x: Tensor) -> Tensor:
        conv2 = self.conv2(self.conv1(x))
        conv4 = self.conv4(self.conv3(conv2))
        if hasattr(self, "attention_block"):
            conv4 = self.attention_block(conv4)
        conv5 = F.relu(self.conv5(conv4) + self.redir2(conv2))
        return F.relu(self.conv6(conv5) + self.redir1(x))


def classifier(c: int) -> nn.Sequential:
    """The official cost classifier: 3-D conv-BN-ReLU, then a 3x3x3 conv to one channel (keys ``.0.*``, ``.2``)."""
    return nn.Sequential(conv_bn(c, c, 3, 1, 1, is_3d=True), nn.ReLU(inplace=True), nn.Conv3d(c, 1, 3, padding=1, bias=False))


class PlaneShifts:
    """Right features shifted by ``d`` columns and left-column masks for every plane ``d``, without
    size-dependent branches (exports keep H and W symbolic, and ``d`` may exceed the width of a
    small input, where a plane is all zeros as in the official loops)."""

    def __init__(self, right: Tensor, planes: int) -> None:
        self.planes = planes
        self.padded = F.pad(right, (planes, 0))  # zeros enter from the left
        self.cols = torch.arange(right.shape[-1], device=right.device)

    def right(self, d: int) -> Tensor:
        """``right`` moved right by ``d`` columns (zero where ``x < d``)."""
        return self.padded[..., self.planes - d: self.padded.shape[-1] - d]

    def valid(self, d: int, dtype: torch.dtype) -> Tensor:
        """``[W]``: 1 where ``x >= d`` (a match exists at disparity ``d``), else 0."""
        return (self.cols >= d).to(dtype)


def gwc_volume(left: Tensor, right: Tensor, planes: int, groups: int) -> Tensor:
    """Group-wise correlation ``[B,G,planes,H,W]``: plane ``d`` is the channel-group mean of
    ``left * right shifted by d``, zero where ``x < d`` (1/4-resolution px)."""
    b, c, h, w = left.shape
    shifts = PlaneShifts(right, planes)
    # one plane at a time: the product of all planes at once would hold 48x the features
    planes_ = [(left * shifts.right(d)).view(b, groups, c // groups, h, w).mean(dim=2) for d in range(planes)]
    return torch.stack(planes_, dim=2)


def concat_volume(left: Tensor, right: Tensor, planes: int, *, mask_left: bool) -> Tensor:
    """Concatenation volume ``[B,2C,planes,H,W]`` of left features and right features shifted by
    ``d`` (zero where ``x < d``). ``mask_left``: zero the left half there too (GwcNet); ACVNet keeps
    the left features everywhere."""
    shifts = PlaneShifts(right, planes)
    lefts = [left * shifts.valid(d, left.dtype) if mask_left else left for d in range(planes)]
    rights = [shifts.right(d) for d in range(planes)]
    return torch.cat((torch.stack(lefts, dim=2), torch.stack(rights, dim=2)), dim=1)


class CostVolumeNet(StereoNet):
    """What the published networks share around their official layers: input checks and
    normalisation, and the final cost -> disparity with a swappable head.

    ``forward(left, right)``: 0-255 RGB ``[B,3,H,W]`` (H, W multiples of 32), returns disparity
    ``[B,H,W]`` (input-resolution px), or the outputs of ``output_names()`` (risk, interval); subclasses
    provide :meth:`final_cost` (the last classifier's ``[B,1,D/4,H/4,W/4]`` logits).
    """

    cfg: ArchConfig

    @property
    def planes(self) -> int:
        """Planes of the 1/4-resolution volumes (``max_disp // 4``, the official ``self.maxdisp // 4``)."""
        return int(self.cfg.max_disp) // 4

    def final_cost(self, left: Tensor, right: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def probabilities(self, cost: Tensor) -> Tensor:
        """``[B,1,D/4,H/4,W/4]`` logits -> ``[B,max_disp,H,W]`` softmax over 1-px hypotheses 0..max_disp-1
        (the official trilinear upsampling: scale 4 in every axis is its size ``[maxdisp, H, W]``)."""
        up = F.interpolate(cost.float(), scale_factor=4.0, mode="trilinear", align_corners=False)
        return F.softmax(up[:, 0], dim=1)

    def hypotheses(self, device: torch.device | None = None) -> Tensor:
        """``[max_disp]`` hypotheses ``0, 1, ..., max_disp - 1`` px (the official ``disparity_regression``)."""
        return torch.arange(int(self.cfg.max_disp), device=device, dtype=torch.float32)

    def forward(self, left: Tensor, right: Tensor):
        self._check_inputs(left, right)
        # the layers run in the parameters' dtype (fp16 after .half(), the --fp16 export); the
        # softmax and the head run in fp32 (stereorisk.nn.model.FP32_PARTS)
        x = [((t.float() - self.mean.float()) / self.std.float()).to(self.mean.dtype) for t in (left, right)]
        prob = self.probabilities(self.final_cost(*x))
        disp = self.hypotheses(left.device)
        c = self.cfg
        out = disparity_head(prob, disp, c, uniform=True)  # 1-px uniform grid shared by every pixel
        return self.head_outputs(out, prob, disp)


class GwcNet(CostVolumeNet):
    """GwcNet-g (group-wise correlation volume, 40 groups) or GwcNet-gc (plus a 12-channel
    concatenation volume): ``ArchConfig(arch="gwcnet-g" | "gwcnet-gc")``. Official names and shapes:
    6,518,560 / 6,909,728 parameters."""

    groups = 40

    def __init__(self, cfg: ArchConfig) -> None:
        super().__init__(cfg)
        self.concat_channels = 12 if cfg.arch == "gwcnet-gc" else 0
        self.feature_extraction = FeatureExtraction(self.concat_channels)
        self.dres0 = nn.Sequential(conv_bn(self.groups + 2 * self.concat_channels, 32, 3, 1, 1, is_3d=True),
                                   nn.ReLU(inplace=True), conv_bn(32, 32, 3, 1, 1, is_3d=True), nn.ReLU(inplace=True))
        self.dres1 = nn.Sequential(conv_bn(32, 32, 3, 1, 1, is_3d=True), nn.ReLU(inplace=True),
                                   conv_bn(32, 32, 3, 1, 1, is_3d=True))
        self.dres2, self.dres3, self.dres4 = Hourglass(32), Hourglass(32), Hourglass(32)
        # classif0-2 serve only the official training loss; they are kept so checkpoints load strictly
        self.classif0, self.classif1, self.classif2, self.classif3 = (classifier(32) for _ in range(4))

    def final_cost(self, left: Tensor, right: Tensor) -> Tensor:
        b = left.shape[0]
        f = self.feature_extraction(torch.cat((left, right), dim=0))  # one pass, same BN (eval) statistics
        volume = gwc_volume(f["gwc"][:b], f["gwc"][b:], self.planes, self.groups)
        if self.concat_channels:
            volume = torch.cat((volume, concat_volume(f["concat"][:b], f["concat"][b:], self.planes, mask_left=True)), dim=1)
        cost0 = self.dres0(volume)
        cost0 = self.dres1(cost0) + cost0
        return self.classif3(self.dres4(self.dres3(self.dres2(cost0))))
