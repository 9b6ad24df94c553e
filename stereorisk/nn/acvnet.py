"""ACVNet (Xu et al., CVPR 2022, "Attention Concatenation Volume"), the ``acv`` model of
gangweiX/ACVNet at maxdisp 192, laid out so that its official checkpoints load as they are
(7,173,488 parameters; see :mod:`stereorisk.nn.gwcnet` for why the nesting follows the official code).

The attention weights come from a group-wise correlation volume refined by multi-scale patch
convolutions and an attention hourglass; they weight a concatenation volume (softmax over the
disparity planes), which two more hourglasses aggregate. Each hourglass holds a windowed
self-attention at its 1/16-resolution bottleneck (:class:`WindowAttention`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stereorisk.config import ArchConfig
from stereorisk.nn.gwcnet import CostVolumeNet, FeatureExtraction, Hourglass, classifier, concat_volume, conv_bn, gwc_volume


class WindowAttention(nn.Module):
    """Multi-head self-attention inside non-overlapping ``4x4x4`` windows of a ``[B,C,D,H,W]`` volume.

    H and W are zero-padded on the bottom/right to multiples of 4 (D must be one). The official
    code masks attention between real and padded positions, but its mask is built with slices
    ``[-pad:]``, which select everything when a pad is 0: the mask takes effect only when both H and
    W were padded. That behaviour is reproduced (``_mask``) so official weights give official outputs.
    """

    def __init__(self, channels: int, heads: int = 16, window: int = 4) -> None:
        super().__init__()
        self.heads, self.window = heads, window
        self.scale = (channels // heads) ** -0.5
        self.qkv_3d = nn.Linear(channels, 3 * channels, bias=True)
        self.final1x1 = nn.Conv3d(channels, channels, 1)

    def _mask(self, h0: int, w0: int, h: int, w: int, device: torch.device) -> Tensor:
        """``[1, windows of one D-slab, k, k]`` additive mask (0 or -1000) for the padded positions."""
        k = self.window
        rows = torch.arange(h, device=device).view(h, 1) >= h0
        cols = torch.arange(w, device=device).view(1, w) >= w0
        # tensor ops, not Python tests on sizes: exports keep H and W symbolic
        both = (rows.any() & cols.any()).float()  # the official [-0:] slices: see the class docstring
        pad = (rows | cols).float() * both
        pad = pad.view(h // k, k, w // k, k).transpose(1, 2).reshape(1, (h // k) * (w // k), k * k)
        return (pad.unsqueeze(2) - pad.unsqueeze(3)).ne(0).float() * -1000.0  # [1, hw, k*k, k*k]

    def pad(self, x: Tensor) -> Tensor:
        """``x`` zero-padded on the bottom/right to multiples of the window in H and W."""
        k = self.window
        return F.pad(x, (0, (k - x.shape[-1] % k) % k, 0, (k - x.shape[-2] % k) % k))

    def logits(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Scaled query-key products ``[B, windows, heads, k^3, k^3]`` of a padded ``[B,C,D,H,W]``
        volume (:meth:`pad`), before the padding mask, and the values ``[B, windows, heads, k^3,
        C/heads]``; windows in (D-slab, row, column) order, tokens in (kd, kh, kw)."""
        b, c, d0, h, w = x.shape
        k = self.window
        # [B, nd, nh, nw, kd, kh, kw, C]: one row per window position
        tokens = x.view(b, c, d0 // k, k, h // k, k, w // k, k).permute(0, 2, 4, 6, 3, 5, 7, 1)
        windows = (d0 // k) * (h // k) * (w // k)
        qkv = self.qkv_3d(tokens).reshape(b, windows, k ** 3, 3, self.heads, c // self.heads).permute(3, 0, 1, 4, 2, 5)
        q, kk, v = qkv[0], qkv[1], qkv[2]  # [B, windows, heads, k^3, C/heads]
        return (q @ kk.transpose(-2, -1)) * self.scale, v

    def forward(self, x: Tensor) -> Tensor:
        b, c, d0, h0, w0 = x.shape
        k = self.window
        x = self.pad(x)
        h, w = x.shape[-2:]
        attn, v = self.logits(x)
        nd, nh, nw = d0 // k, h // k, w // k
        # the per-slab mask repeats over the nd slabs and the k depth positions
        attn = attn.float() + self._mask(h0, w0, h, w, x.device).repeat(1, nd, k, k).unsqueeze(2)
        # the softmax in fp32 also in an fp16 network (FP32_PARTS)
        out = (attn.softmax(dim=-1).to(v.dtype) @ v).view(b, nd, nh, nw, self.heads, k, k, k, c // self.heads)
        out = out.permute(0, 4, 8, 1, 5, 2, 6, 3, 7).reshape(b, c, d0, h, w)[:, :, :, :h0, :w0]
        return self.final1x1(out)


def _attention_hourglass(c: int) -> Hourglass:
    return Hourglass(c, attention=WindowAttention(4 * c, heads=16, window=4))


class ACVNet(CostVolumeNet):
    """ACVNet (``ArchConfig(arch="acvnet")``), official names and shapes; inference returns the last
    hourglass's disparity (the official ``pred2``); the attention and intermediate predictions of
    the official training loss are not computed."""

    groups, concat_channels = 40, 32

    def __init__(self, cfg: ArchConfig) -> None:
        super().__init__(cfg)
        self.feature_extraction = FeatureExtraction()
        self.concatconv = nn.Sequential(conv_bn(320, 128, 3, 1, 1), nn.ReLU(inplace=True),
                                        nn.Conv2d(128, self.concat_channels, 1, bias=False))
        # multi-scale patch convolutions over the correlation groups (8 | 16 | 16, dilations 1, 2, 3)
        self.patch = nn.Conv3d(40, 40, (1, 3, 3), padding=(0, 1, 1), groups=40, bias=False)
        self.patch_l1 = nn.Conv3d(8, 8, (1, 3, 3), padding=(0, 1, 1), groups=8, bias=False)
        self.patch_l2 = nn.Conv3d(16, 16, (1, 3, 3), padding=(0, 2, 2), dilation=(1, 2, 2), groups=16, bias=False)
        self.patch_l3 = nn.Conv3d(16, 16, (1, 3, 3), padding=(0, 3, 3), dilation=(1, 3, 3), groups=16, bias=False)
        self.dres1_att_ = nn.Sequential(conv_bn(40, 32, 3, 1, 1, is_3d=True), nn.ReLU(inplace=True),
                                        conv_bn(32, 32, 3, 1, 1, is_3d=True))
        self.dres2_att_ = _attention_hourglass(32)
        self.classif_att_ = classifier(32)
        self.dres0 = nn.Sequential(conv_bn(2 * self.concat_channels, 32, 3, 1, 1, is_3d=True), nn.ReLU(inplace=True),
                                   conv_bn(32, 32, 3, 1, 1, is_3d=True), nn.ReLU(inplace=True))
        self.dres1 = nn.Sequential(conv_bn(32, 32, 3, 1, 1, is_3d=True), nn.ReLU(inplace=True),
                                   conv_bn(32, 32, 3, 1, 1, is_3d=True))
        self.dres2, self.dres3 = _attention_hourglass(32), _attention_hourglass(32)
        # classif0/1 serve only the official training loss; kept so checkpoints load strictly
        self.classif0, self.classif1, self.classif2 = (classifier(32) for _ in range(3))

    def attention_weights(self, gwc_left: Tensor, gwc_right: Tensor) -> Tensor:
        """``[B,1,D/4,H/4,W/4]`` attention logits from the correlation volume of 320-channel features."""
        gwc = self.patch(gwc_volume(gwc_left, gwc_right, self.planes, self.groups))
        patches = torch.cat((self.patch_l1(gwc[:, :8]), self.patch_l2(gwc[:, 8:24]), self.patch_l3(gwc[:, 24:40])), dim=1)
        return self.classif_att_(self.dres2_att_(self.dres1_att_(patches)))

    def final_cost(self, left: Tensor, right: Tensor) -> Tensor:
        b = left.shape[0]
        gwc = self.feature_extraction(torch.cat((left, right), dim=0))["gwc"]
        att = self.attention_weights(gwc[:b], gwc[b:])
        concat = self.concatconv(gwc)
        volume = F.softmax(att.float(), dim=2).to(att.dtype) * concat_volume(concat[:b], concat[b:], self.planes, mask_left=False)
        cost0 = self.dres0(volume)
        cost0 = self.dres1(cost0) + cost0
        return self.classif2(self.dres3(self.dres2(cost0)))
