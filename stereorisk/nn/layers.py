"""One building block for every 2-D / 3-D convolution of the network (as in IGEV/ACVNet's BasicConv)."""

from __future__ import annotations

from torch import Tensor, nn


class BasicConv(nn.Module):
    """Conv (or transposed conv) + optional BatchNorm + optional ReLU, in 2-D or 3-D.

    Args mirror the appendix tables: ``kernel``, ``stride``, ``dilation``; ``deconv=True`` builds a
    stride-2 transposed convolution that exactly doubles every spatial size.
    Input ``[B,C,H,W]`` (2-D) or ``[B,C,D,H,W]`` (3-D).
    """

    def __init__(
        self,
        cin: int,
        cout: int,
        *,
        is_3d: bool = False,
        deconv: bool = False,
        bn: bool = True,
        relu: bool = True,
        kernel: int = 3,
        stride: int = 1,
        dilation: int = 1,
    ) -> None:
        super().__init__()
        pad = dilation * (kernel - 1) // 2
        if deconv:
            cls = nn.ConvTranspose3d if is_3d else nn.ConvTranspose2d
            self.conv = cls(cin, cout, kernel, stride=2, padding=pad, output_padding=1, bias=not bn)
        else:
            cls = nn.Conv3d if is_3d else nn.Conv2d
            self.conv = cls(cin, cout, kernel, stride=stride, padding=pad, dilation=dilation, bias=not bn)
        norm = nn.BatchNorm3d if is_3d else nn.BatchNorm2d
        self.bn = norm(cout) if bn else nn.Identity()
        self.relu = nn.ReLU(inplace=True) if relu else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return self.relu(self.bn(self.conv(x)))


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convs with a skip (1x1 projection when the shape changes)."""

    def __init__(self, cin: int, cout: int, *, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = BasicConv(cin, cout, stride=stride, dilation=dilation)
        self.conv2 = BasicConv(cout, cout, dilation=dilation, relu=False)
        self.skip = (
            BasicConv(cin, cout, kernel=1, stride=stride, relu=False)
            if stride != 1 or cin != cout
            else nn.Identity()
        )
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.relu(self.conv2(self.conv1(x)) + self.skip(x))
