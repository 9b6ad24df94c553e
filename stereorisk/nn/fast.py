"""The ``fast`` network (issue 56): a stereo network designed for CPU cost, with the L1-risk head.

Where the cascade spends its FLOPs (3-D hourglasses over a 4-D volume), this one follows the
efficient 2-D designs (LightStereo, MobileStereoNet-2D): the cost volume at 1/4 resolution is a
correlation with the disparity hypotheses as channels, ``[B, D/4, H/4, W/4]``, aggregated by a small
2-D U-Net of inverted-residual blocks (MobileNetV2's: 1x1 expand, 3x3 depthwise, 1x1 project) that
sees the left image's features as context; its ``D/4`` logits per pixel are interpolated to the
1-px hypotheses ``0 .. max_disp - 1`` and the disparity is the L1-risk minimiser of their softmax
(the paper's head, :func:`~stereorisk.nn.risk.disparity_head`), at 1/4 resolution, brought to the
input's by RAFT's convex upsampling (:class:`ConvexUpsample`, as LightStereo and RAFT-Stereo do).
The risk and the interval come from the same density (:meth:`StereoNet.head_outputs`) and are
upsampled with the same weights.

With ``cost_filter`` blocks (the ``fast-filter`` preset), the volume is a group-wise correlation
``[B, cost_width, D/4, H/4, W/4]`` (4 groups by default; computed inside ``cost_filter``, fused with its stem) first filtered by
:class:`CostFilter`, whose weights are shared along the
disparity axis, as a 3-D aggregation's are: the 2-D U-Net learns each hypothesis channel on its
own, and the first design, trained from scratch, predicted nothing above ~125 px after 4,000 steps
(``training/disparity_reach.py``), where the cascade reaches 170. The filtered volume is both the
U-Net's input and a residual on its logits, so every hypothesis gets the same matching evidence.

Stages (their names prefix the exported ONNX nodes: ``export.flops`` counts each):
``features`` (shared by both views), ``volume`` (correlation, no weights), ``cost_filter``,
``context``, ``aggregation``, ``head``, ``upsample``. Inputs 0-255 RGB ``[B,3,H,W]``, H and W
multiples of 32.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stereorisk.config import ArchConfig
from stereorisk.nn.gwcnet import PlaneShifts, gwc_volume
from stereorisk.nn.model import StereoNet
from stereorisk.nn.risk import disparity_head


def _softmax(x: Tensor, dim: int) -> Tensor:
    """``softmax(x, dim)``, written out (max, exp, sum, divide): the same values to rounding, but ONNX
    ``Softmax`` on an axis that is not the last one ran 3.5-4.4x slower on onnxruntime's CPU provider
    (it transposes the volume) and 1.6-2x slower on OpenVINO: onnxruntime spent ~110 ms on the
    hypotheses' softmax and ~135 ms on the convex weights' at 384x1248 (one thread, 2-core AMD EPYC
    Zen 5), ~30 ms each written out."""
    e = torch.exp(x - x.amax(dim, keepdim=True))
    return e / e.sum(dim, keepdim=True)


def _eval_affine(bn: nn.BatchNorm2d) -> tuple[Tensor, Tensor]:
    """An eval-mode batch norm as ``x * scale + shift``, each ``[C]``: folded into the convolution before it."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return scale, bn.bias - bn.running_mean * scale


def _conv_bn(cin: int, cout: int, kernel: int = 3, stride: int = 1, groups: int = 1, act: bool = True) -> nn.Sequential:
    layers = [nn.Conv2d(cin, cout, kernel, stride, kernel // 2, groups=groups, bias=False), nn.BatchNorm2d(cout)]
    return nn.Sequential(*layers, nn.ReLU6(inplace=True)) if act else nn.Sequential(*layers)


class InvertedResidual(nn.Module):
    """MobileNetV2's block: 1x1 expand (x``expand``), 3x3 depthwise (``stride``), 1x1 project; a skip
    where the shape is kept."""

    def __init__(self, cin: int, cout: int, stride: int = 1, expand: int = 4) -> None:
        super().__init__()
        mid = cin * expand
        self.block = nn.Sequential(_conv_bn(cin, mid, 1), _conv_bn(mid, mid, 3, stride, groups=mid),
                                   _conv_bn(mid, cout, 1, act=False))
        self.skip = stride == 1 and cin == cout

    def forward(self, x: Tensor) -> Tensor:
        y = self.block(x)
        return x + y if self.skip else y


class Features(nn.Module):
    """Matching features at 1/4 resolution, ``[B, channels, H/4, W/4]`` (from ImageNet-normalised RGB)."""

    def __init__(self, channels: int = 32) -> None:
        super().__init__()
        self.net = nn.Sequential(_conv_bn(3, 16, 3, 2), InvertedResidual(16, 24, 2, expand=2),
                                 InvertedResidual(24, 24, expand=3), InvertedResidual(24, channels, expand=3),
                                 nn.Conv2d(channels, channels, 1))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class Aggregation(nn.Module):
    """A 2-D U-Net of inverted-residual blocks at 1/4, 1/8 and 1/16 of the input: ``[B, cin, h, w]``
    -> ``[B, planes, h, w]`` logits, one per 4-px disparity hypothesis."""

    def __init__(self, cin: int, planes: int, widths: tuple[int, int, int] = (48, 64, 96)) -> None:
        super().__init__()
        a, b, c = widths
        self.stem = _conv_bn(cin, a, 1)
        self.enc1 = nn.Sequential(InvertedResidual(a, a, expand=2), InvertedResidual(a, a, expand=2))
        self.enc2 = nn.Sequential(InvertedResidual(a, b, 2, expand=3), InvertedResidual(b, b, expand=3))
        self.enc3 = nn.Sequential(InvertedResidual(b, c, 2, expand=3), InvertedResidual(c, c, expand=3))
        self.dec2 = InvertedResidual(c + b, b, expand=2)
        self.dec1 = InvertedResidual(b + a, a, expand=2)
        self.out = nn.Conv2d(a, planes, 3, padding=1)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(logits [B, planes, h, w], the last decoder features [B, widths[0], h, w])``."""
        e1 = self.enc1(self.stem(x))
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = self.dec2(torch.cat((F.interpolate(e3, size=e2.shape[-2:], mode="bilinear", align_corners=False), e2), 1))
        d1 = self.dec1(torch.cat((F.interpolate(d2, size=e1.shape[-2:], mode="bilinear", align_corners=False), e1), 1))
        return self.out(d1), d1


class _FilterBlock(nn.Module):
    """A separable 3-D block on a volume ``[B, C, D, h, w]`` held as ``[B, C, D, h*w]``: a depthwise 3x3
    in the image plane (one kernel per channel, the same at every disparity), then a 3-tap
    convolution along the disparity axis that mixes the channels; residual. Both are 2-D
    convolutions on reshapes of the same memory: OpenVINO runs a Conv3d with 8 channels ~2x slower.
    The number of hypotheses is fixed at construction: the depthwise kernel and its group count
    must be constants of the graph, which a size read from the input is not in a dynamic export."""

    def __init__(self, channels: int, hypotheses: int) -> None:
        super().__init__()
        self.hypotheses = hypotheses
        self.spatial = nn.Parameter(torch.empty(channels, 1, 3, 3))
        nn.init.kaiming_normal_(self.spatial, mode="fan_out", nonlinearity="relu")
        self.spatial_bn = nn.BatchNorm2d(channels)
        self.disparity = nn.Sequential(nn.Conv2d(channels, channels, (3, 1), padding=(1, 0), bias=False),
                                       nn.BatchNorm2d(channels))

    def forward(self, x: Tensor, h: int, w: int) -> Tensor:
        b, c, d = x.shape[0], self.spatial.shape[0], self.hypotheses
        kernel = self.spatial.repeat_interleave(d, 0)  # [C*D, 1, 3, 3]: channel c's kernel at every disparity
        y = F.conv2d(x.reshape(b, c * d, h, w), kernel, padding=1, groups=c * d).reshape(b, c, d, h * w)
        y = F.relu(self.spatial_bn(y))
        return F.relu(x + self.disparity(y))

    def planes_major(self, x: Tensor) -> Tensor:
        """Eval mode: :meth:`forward` on the volume held disparity-major, ``[B, D*C, h, w]`` (channel
        ``d*C + c``), with both batch norms folded into the convolutions and the 3-tap convolution
        along the disparity axis as one 1x1 convolution by a banded ``[D*C, D*C]`` matrix (zero off
        the three diagonals of blocks). The same function to rounding (``tests/test_fast.py``): no
        reshape between the two convolutions, so OpenVINO keeps the volume in one blocked layout,
        where the reshapes cost 48-84 of 310-430 ms in reorders at 480x640 (one thread, 2-core AMD
        EPYC Zen 5); the band's 4.4 GFLOP at 384x1248 (docs/network.md) cost less than those."""
        d = self.hypotheses
        scale, shift = _eval_affine(self.spatial_bn)
        kernel = (self.spatial * scale.view(-1, 1, 1, 1)).repeat(d, 1, 1, 1)  # channel c's kernel at every d
        y = F.relu(F.conv2d(x, kernel, shift.repeat(d), padding=1, groups=kernel.shape[0]))
        scale, shift = _eval_affine(self.disparity[1])
        taps = self.disparity[0].weight[..., 0] * scale.view(-1, 1, 1)  # [C_out, C_in, 3]: tap t reads d + t - 1
        i = torch.arange(d, device=x.device)
        reads = (i.view(1, -1) - i.view(-1, 1)).to(taps.dtype)  # [D, D]: source plane minus output plane
        band = sum((reads == t - 1).to(taps.dtype)[:, None, :, None] * taps[None, :, None, :, t]
                   for t in range(3))  # [D, C_out, D, C_in]
        return F.relu(x + F.conv2d(y, band.reshape(x.shape[1], x.shape[1], 1, 1), shift.repeat(d)))


class CostFilter(nn.Module):
    """Left and right features -> one cost per hypothesis ``[B, D, h, w]``: their group-wise
    correlation ``[B, groups, D, h, w]`` (GwcNet's), through ``blocks`` separable 3-D blocks whose
    weights are the same at every disparity (so a match learnt at one hypothesis is recognised at
    all): a 1x1x1 stem to ``channels``, the blocks, a 1x1x1 projection (started ~100x smaller than
    He init, as the U-Net's logits)."""

    def __init__(self, blocks: int, hypotheses: int, features: int = 32, groups: int = 4, channels: int = 4) -> None:
        super().__init__()
        # sizes fixed here: a dynamic export cannot make a kernel's shape from the input's
        self.groups, self.hypotheses, self.features = groups, hypotheses, features
        self.stem = nn.Sequential(nn.Conv2d(groups, channels, 1, bias=False), nn.BatchNorm2d(channels),
                                  nn.ReLU(inplace=True))
        self.blocks = nn.ModuleList(_FilterBlock(channels, hypotheses) for _ in range(blocks))
        self.out = nn.Conv2d(channels, 1, 1)
        self.out.weight.data.mul_(0.01)

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        """``left``, ``right`` features ``[B, C, h, w]`` (1/4 resolution) -> ``[B, D, h, w]``."""
        b, _, h, w = left.shape
        d, k = self.hypotheses, self.features // self.groups
        # The correlation's channel-group means and the stem's 1x1 convolution are both linear: one
        # 1x1 convolution per plane does both (gwc_volume then the stem, to rounding). OpenVINO ran
        # the means as ReduceMean on a reshape of each plane's product, reordered out of its blocked
        # layout: 77 of 342 ms at 384x1248 (2-core AMD EPYC); a convolution reads that layout as it is.
        weight = self.stem[0].weight.repeat_interleave(k, dim=1) / k  # [channels, C, 1, 1]
        shifts = PlaneShifts(right, d)
        if not self.training:
            return self._planes_major(left, shifts, weight)
        x = torch.stack([F.conv2d(left * shifts.right(i), weight) for i in range(d)], dim=2)
        return self.filtered(self.stem[2](self.stem[1](x.reshape(b, -1, d, h * w))), h, w)

    def _planes_major(self, left: Tensor, shifts: PlaneShifts, weight: Tensor) -> Tensor:
        """Eval mode (inference, exports): :meth:`forward` with the volume disparity-major ``[B, D*channels,
        h, w]`` from the stem to the projection (:meth:`_FilterBlock.planes_major`), the stem's batch
        norm folded into its per-plane convolution and the projection one grouped 1x1 convolution."""
        d, c = self.hypotheses, weight.shape[0]
        scale, shift = _eval_affine(self.stem[1])
        weight = weight * scale.view(-1, 1, 1, 1)
        x = F.relu(torch.cat([F.conv2d(left * shifts.right(i), weight, shift) for i in range(d)], 1))
        for block in self.blocks:
            x = block.planes_major(x)
        out = self.out.weight.reshape(1, c).repeat(d, 1).view(d, c, 1, 1)  # plane d's projection reads channels d*c ..
        return F.conv2d(x, out, self.out.bias.repeat(d), groups=d)

    def filtered(self, x: Tensor, h: int, w: int) -> Tensor:
        """The blocks and the projection: the stem's output ``[B, channels, D, h*w]`` -> ``[B, D, h, w]``."""
        for block in self.blocks:
            x = block(x, h, w)
        return self.out(x).reshape(x.shape[0], self.hypotheses, h, w)


class ConvexUpsample(nn.Module):
    """RAFT's convex upsampling (Teed & Deng, ECCV 2020; LightStereo and RAFT-Stereo bring their
    disparity to full resolution so): each pixel of the ``factor``-times larger map is a convex
    combination of the 3x3 neighbourhood of its low-resolution pixel, the 9 weights a softmax
    predicted from guidance features, so that a depth edge stays on the side where it belongs.
    Bilinear upsampling blurs it: of the ground truth itself, taken to 1/4 resolution and back, 5-8 %
    of the pixels move by more than 2 px (bad-2) on the card's kinds of scenes
    (``training/upsampling_floor.py``). The neighbourhood
    is edge-replicated at the borders, and built from nine slices, which every runtime exports."""

    def __init__(self, cin: int, factor: int = 4, hidden: int = 48) -> None:
        super().__init__()
        self.factor = factor
        self.mask = nn.Sequential(nn.Conv2d(cin, hidden, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(hidden, 9 * factor * factor, 1))

    def forward(self, guide: Tensor) -> Tensor:
        """``guide`` ``[B, cin, h, w]`` -> the convex weights ``[B, 9, factor^2, h, w]`` (fp32, sum 1
        over dim 1), for :meth:`combine` (a module call, so that the export names its nodes ``upsample``)."""
        m = self.mask(guide).float()
        b, _, h, w = m.shape
        return _softmax(m.view(b, 9, self.factor * self.factor, h, w), dim=1)

    def combine(self, x: Tensor, weights: Tensor) -> Tensor:
        """``x`` ``[B, h, w]`` (a map in input-resolution units: disparity, risk, bounds) upsampled
        with ``weights`` (:meth:`forward`'s) -> ``[B, h * factor, w * factor]``."""
        b, h, w = x.shape
        f = self.factor
        p = F.pad(x.float().unsqueeze(1), (1, 1, 1, 1), mode="replicate")[:, 0]
        around = torch.stack([p[:, i:i + h, j:j + w] for i in range(3) for j in range(3)], 1)  # [B, 9, h, w]
        out = (weights * around.unsqueeze(2)).sum(1)  # [B, f*f, h, w]: sub-pixel (r, c) at channel r*f + c
        return out.view(b, f, f, h, w).permute(0, 3, 1, 4, 2).reshape(b, h * f, w * f)


class FastStereo(StereoNet):
    """``ArchConfig(arch="fast")``: see the module docstring. ``forward(left, right)``: in training
    mode ``{"refined": [B,H,W]}`` (px) and ``"log_probability"`` ``[B, max_disp, H/4, W/4]`` (the
    1-px hypotheses' log-softmax), in eval mode the disparity ``[B,H,W]`` or the outputs of
    :meth:`output_names` (risk, interval)."""

    cfg: ArchConfig
    context_channels = 16
    distillable_outputs = ("log_probability",)  # training mode: a teacher's distribution can be compared

    def __init__(self, cfg: ArchConfig, feature_channels: int = 32) -> None:
        super().__init__(cfg)
        self.planes = int(cfg.max_disp) // 4
        self.features = Features(feature_channels)
        self.cost_filter = CostFilter(cfg.cost_filter, self.planes, feature_channels, groups=cfg.cost_width,
                                      channels=cfg.cost_width) if cfg.cost_filter else None
        self.context = _conv_bn(feature_channels, self.context_channels, 1)
        self.aggregation = Aggregation(self.planes + self.context_channels, self.planes)
        self.upsample = ConvexUpsample(self.aggregation.out.in_channels, factor=4)
        # logits start ~100x smaller than He init, a flat distribution over the hypotheses: with
        # full-size logits the softmax saturates on one hypothesis within tens of steps (measured on
        # the cascade's first run, stereorisk.nn.model.StereoRisk._init_weights)
        self.aggregation.out.weight.data.mul_(0.01)
        # Linear interpolation along the disparity axis (4-px hypotheses -> 1-px, half-pixel centres,
        # clamped at the ends: trilinear with align_corners=False) is one fixed [max_disp, D/4] matrix
        # per pixel: a 1x1 convolution. OpenVINO ran it as a 5-D Interpolate, 36-43 ms of 226-342 at
        # 384x1248 (2-core AMD EPYC). Not persistent: checkpoints hold no copy of a constant.
        eye = torch.eye(self.planes).view(self.planes, 1, self.planes, 1, 1)
        spread = F.interpolate(eye, scale_factor=(4.0, 1.0, 1.0), mode="trilinear", align_corners=False)
        self.register_buffer("to_pixels", spread.view(self.planes, -1).t().reshape(-1, self.planes, 1, 1).contiguous(),
                             persistent=False)

    def pixel_logits(self, logits: Tensor) -> Tensor:
        """``[B, D/4, h, w]`` logits -> ``[B, max_disp, h, w]`` logits of the 1-px hypotheses (linear in
        the disparity axis), in fp32 (as every head here)."""
        return F.conv2d(logits.float(), self.to_pixels.float())

    def probabilities(self, logits: Tensor) -> Tensor:
        """``[B, D/4, h, w]`` logits -> ``[B, max_disp, h, w]`` softmax over the 1-px hypotheses."""
        return _softmax(self.pixel_logits(logits), dim=1)

    def forward(self, left: Tensor, right: Tensor):
        self._check_inputs(left, right)
        b = left.shape[0]
        x = ((torch.cat((left, right), 0).float() - self.mean.float()) / self.std.float()).to(self.mean.dtype)
        f = self.features(x)
        if self.cost_filter is None:
            volume = gwc_volume(f[:b], f[b:], self.planes, 1)[:, 0]  # [B, D/4, h, w]: the hypotheses as channels
        else:
            volume = self.cost_filter(f[:b], f[b:])
        logits, guide = self.aggregation(torch.cat((volume, self.context(f[:b])), 1))
        if self.cost_filter is not None:
            logits = logits + volume  # the disparity-shared evidence reaches every hypothesis's logit
        pixel = self.pixel_logits(logits)
        prob = _softmax(pixel, dim=1)
        disp = torch.arange(int(self.cfg.max_disp), device=left.device, dtype=torch.float32)
        y = disparity_head(prob, disp, self.cfg, uniform=True)  # full-resolution px, at 1/4 of the size
        weights = self.upsample(guide)
        if self.training:  # the log-distribution is what a teacher's is compared with (stereorisk.train.distill)
            return {"refined": self.upsample.combine(y, weights), "log_probability": torch.log_softmax(pixel, dim=1)}
        return self.head_outputs(y, prob, disp, upsample=lambda m: self.upsample.combine(m, weights))


def build_fast(**head) -> FastStereo:
    """The ``fast`` network with random weights and the L1-risk head (``head`` fields of
    :class:`~stereorisk.config.ArchConfig` change it: ``head="expectation"``, ``sigma`` ...)."""
    return FastStereo(ArchConfig(arch="fast", **{"head": "risk", **head}))


__all__ = ["Aggregation", "ConvexUpsample", "CostFilter", "FastStereo", "Features", "InvertedResidual", "build_fast"]
