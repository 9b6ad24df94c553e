"""3-D cost aggregation: stacked hourglasses with attention gates (appendix "3D hourglass" table)."""

from __future__ import annotations

import torch
import torch.utils.checkpoint
from torch import Tensor, nn

from stereorisk.nn.layers import BasicConv


def _stats_once(module: nn.Module):
    """``module`` as a function whose second call (the backward pass's recomputation under
    activation checkpointing) leaves batch-norm running statistics alone: they are updated once per
    step, as without checkpointing (the recomputation itself is exact: it uses batch statistics)."""
    calls = [0]

    def run(x: Tensor) -> Tensor:
        calls[0] += 1
        if calls[0] == 1:
            return module(x)
        norms = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        saved = [(m.momentum, m.num_batches_tracked.clone()) for m in norms]
        for m in norms:
            m.momentum = 0.0  # running = (1 - 0) * running + 0 * batch
        try:
            return module(x)
        finally:
            for m, (mom, tracked) in zip(norms, saved):
                m.momentum = mom
                m.num_batches_tracked.copy_(tracked)

    return run


class AttentionGate(nn.Module):
    """``x * sigmoid(conv(conv(x)))``: 3x3x3 to ``hidden``, 3x3x3 back to ``x``'s width (Atte-4/5/6)."""

    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.gate = nn.Sequential(
            BasicConv(channels, hidden, is_3d=True),
            BasicConv(hidden, channels, is_3d=True, bn=False, relu=False),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x * torch.sigmoid(self.gate(x))


class Hourglass(nn.Module):
    """One 3-D hourglass: down to 1/2 and 1/4 of ``[D,H,W]`` and back up, with attention gates.

    Input/output ``[B,C,D,H,W]``; D, H and W must be multiples of 4.
    """

    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1 = BasicConv(c, 2 * c, is_3d=True, stride=2)
        self.conv2 = BasicConv(2 * c, 2 * c, is_3d=True)
        self.conv3 = BasicConv(2 * c, 4 * c, is_3d=True, stride=2)
        self.conv4 = BasicConv(4 * c, 4 * c, is_3d=True)
        self.att4 = AttentionGate(4 * c, c)
        self.conv5 = BasicConv(4 * c, 2 * c, is_3d=True, deconv=True, relu=False)
        self.att5 = AttentionGate(2 * c, c)
        self.conv6 = BasicConv(2 * c, c, is_3d=True, deconv=True, relu=False)
        self.att6 = AttentionGate(c, c)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        c2 = self.conv2(self.conv1(x))
        c4 = self.att4(self.conv4(self.conv3(c2)))
        c5 = self.att5(self.relu(self.conv5(c4) + c2))
        return self.att6(self.relu(self.conv6(c5) + x))


class CostAggregation(nn.Module):
    """Volume ``[B, 2F, N, H, W]`` -> logits ``[B, N, H, W]``.

    Two 3-D convs reduce the concatenated features to C channels (PSMNet's ``dres0``; the paper's
    table starts at the hourglass input, which has C channels), then ``hourglasses`` stacked
    hourglasses and a two-layer classifier (PSMNet's) to one cost per hypothesis.
    """

    def __init__(self, cin: int, c: int, hourglasses: int) -> None:
        super().__init__()
        self.reduce = nn.Sequential(BasicConv(cin, c, is_3d=True), BasicConv(c, c, is_3d=True))
        self.hourglasses = nn.Sequential(*(Hourglass(c) for _ in range(hourglasses)))
        self.classify = nn.Sequential(
            BasicConv(c, c, is_3d=True), nn.Conv3d(c, 1, 3, padding=1, bias=False)
        )
        # Training option (recipe field activation_checkpointing): each hourglass's activations are
        # recomputed in the backward pass instead of stored; the 3-D volumes hold most of a step's memory.
        self.checkpointing = False

    def forward(self, volume: Tensor) -> Tensor:
        x = self.reduce(volume)
        if self.checkpointing and self.training and torch.is_grad_enabled():
            for hourglass in self.hourglasses:
                x = torch.utils.checkpoint.checkpoint(_stats_once(hourglass), x, use_reentrant=False)
        else:
            x = self.hourglasses(x)
        return self.classify(x)[:, 0]  # [:, 0], not squeeze: no ONNX If
