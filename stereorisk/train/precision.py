"""Training precision: which autocast dtype a recipe's ``amp`` means on a device, and whether this
CPU's bf16 backward can be trusted.

On a 2-core AMD EPYC with AVX512-BF16 and no AMX (Zen 4), PyTorch 2.13's oneDNN bf16 ``Conv3d``
weight gradient is wrong for volumes of depth 2 (a 3x3x3 kernel, padding 1; the deepest level of the
cascade's hourglasses at a few hypotheses): it reads memory it never wrote, so the gradient is off
by up to 1e37 times its size or NaN, from run to run, while the forward, the input gradient and the
same convolution with oneDNN off are right. That is the likeliest cause of the bf16 divergence of issue
34's photo-finetune on that CPU (docs/amp.md) and a flaky one-step training test. A fault that depends on the CPU, the
thread count and the library version is measured, not looked up: :func:`bf16_backward_fault` runs a
few such convolutions against a float64 reference before a bf16 run starts.

Only depth 2 is wrong there (a sweep of stride-1, stride-2 and transposed 3x3x3 convolutions on depths
1-6: every wrong one was a stride-1 convolution of a depth-2 volume), and those are the cascade's smallest
volumes, so where the fault shows a bf16 run keeps every Conv3d on a volume of depth 2 or less in fp32
(:func:`guard_shallow_conv3d`) and runs the rest in bf16, 1.7x faster than fp32 per training step of
the ``small`` preset on that EPYC (docs/amp.md). Deeper volumes are probed too (:func:`bf16_deep_fault`): where
they are wrong as well, bf16 training is refused.
"""

from __future__ import annotations

import functools
import math

import torch

from stereorisk.errors import StereoRiskError
from stereorisk.runtime import cpu_supports_bf16

# (in channels, out channels, depth, height, width) of the probe's volumes: depth 2, where the fault
# shows; with 1 thread every one of these failed on the Zen 4 EPYC, with 2 threads the 32-channel ones.
PROBE_SHAPES = ((4, 16, 2, 4, 8), (4, 32, 2, 4, 8), (16, 32, 2, 2, 8), (1, 32, 2, 8, 16))
# The same kinds of volume, deeper: what a guarded bf16 run still computes in bf16.
DEEP_PROBE_SHAPES = ((4, 16, 3, 4, 8), (4, 32, 4, 4, 8), (16, 32, 3, 2, 8), (1, 32, 6, 8, 16))
# Volumes this shallow run in fp32 under a guarded bf16 run (:func:`guard_shallow_conv3d`).
SHALLOW_DEPTH = 2
# bf16 has an 8-bit mantissa: a right gradient is within ~0.5 % of float64 on these sums (measured
# 0.2-0.4 %); the fault is off by orders of magnitude.
PROBE_TOLERANCE = 0.05


def conv3d_weight_grad_error(shape: tuple[int, int, int, int, int], seed: int = 0) -> float:
    """Largest relative error of the bf16-autocast ``Conv3d`` weight gradient (3x3x3, padding 1) on
    one ``[1, cin, D, H, W]`` volume with ``cout`` filters against float64 on the same bf16-rounded
    operands; ``inf`` when it is not finite."""
    cin, cout, d, h, w = shape
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1, cin, d, h, w, generator=g).requires_grad_(True)
    weight = (torch.randn(cout, cin, 3, 3, 3, generator=g) * 0.1).requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = torch.nn.functional.conv3d(x, weight, padding=1)
    upstream = torch.randn(y.shape, generator=g)
    y.backward(upstream.to(y.dtype))
    ref = torch.nn.grad.conv3d_weight(x.detach().bfloat16().double(), weight.shape,
                                      upstream.bfloat16().double(), padding=1)
    err = float((weight.grad.double() - ref).abs().max() / ref.abs().max())
    return err if math.isfinite(err) else float("inf")


@functools.lru_cache(maxsize=None)
def _fault(threads: int, deep: bool) -> str | None:
    shapes = DEEP_PROBE_SHAPES if deep else PROBE_SHAPES
    worst = max(conv3d_weight_grad_error(s, seed=i) for i, s in enumerate(shapes))
    if worst <= PROBE_TOLERANCE:
        return None
    how = "non-finite" if worst == float("inf") else f"{worst:.3g} off, relative to float64"
    where = "volumes of depth 3 to 6" if deep else "a depth-2 volume"
    return (f"this CPU's bf16 Conv3d weight gradient is wrong on {where} ({how}; {threads} thread(s), "
            f"oneDNN in torch {torch.__version__})")


def bf16_backward_fault() -> str | None:
    """None when bf16 training's convolution gradients on this CPU match float64 on depth-2 volumes
    (the probe of :data:`PROBE_SHAPES`, 0.7 s on the 2-core AMD EPYC, once per thread count), else
    what is wrong, in words."""
    return _fault(torch.get_num_threads(), False)


def bf16_deep_fault() -> str | None:
    """As :func:`bf16_backward_fault`, on the deeper volumes of :data:`DEEP_PROBE_SHAPES` (what a run
    guarded by :func:`guard_shallow_conv3d` still computes in bf16)."""
    return _fault(torch.get_num_threads(), True)


def _shallow_in_fp32(forward):
    def guarded(x: torch.Tensor) -> torch.Tensor:
        if x.shape[2] <= SHALLOW_DEPTH and torch.is_autocast_enabled("cpu"):
            with torch.autocast("cpu", enabled=False):
                return forward(x.float())
        return forward(x)
    return guarded


def guard_shallow_conv3d(model: torch.nn.Module, dtype: torch.dtype | None, device: torch.device) -> int:
    """Where bf16 training on this CPU needs it (``dtype`` bf16, a CPU ``device``, and
    :func:`bf16_backward_fault` finds the depth-2 fault), make every ``Conv3d`` of ``model`` run in fp32
    on an input ``[B, C, D, H, W]`` with ``D`` <= :data:`SHALLOW_DEPTH` (autocast off, the input cast
    to fp32; the weights and the state dict are unchanged). Returns how many layers were guarded."""
    if dtype != torch.bfloat16 or device.type != "cpu" or bf16_backward_fault() is None:
        return 0
    convs = [m for m in model.modules() if isinstance(m, torch.nn.Conv3d)]
    for conv in convs:
        conv.forward = _shallow_in_fp32(conv.forward)
    return len(convs)


def autocast_dtype(amp: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype for ``amp`` (auto | off | bf16 | fp16) on ``device``; None means fp32.

    ``auto``: bf16 on a CUDA device that has it (else fp16), bf16 on a CPU with native bf16 (AMX /
    AVX512-BF16: a 2-thread matmul 5x faster than fp32 on this project's CI machine) whose bf16
    backward passes :func:`bf16_deep_fault` (with :func:`guard_shallow_conv3d` where only depth 2 is
    wrong), fp32 on other CPUs (emulated bf16 is slower than fp32). ``bf16`` on a CPU whose deeper
    volumes fail the probe too is refused (the run would train on garbage gradients). Whatever the dtype, the network keeps sampling positions, softmax and the
    risk head in fp32 (``model.FP32_PARTS``).
    """
    if amp == "off":
        return None
    if device.type == "cuda":
        if amp == "auto":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.bfloat16 if amp == "bf16" else torch.float16
    if amp == "fp16":
        # CPU fp16 autocast has no fast kernels and fp16 gradients would need a scaler: refuse.
        raise StereoRiskError("amp=fp16 needs a CUDA device; on a CPU use `amp=bf16` or `amp=off`")
    if amp == "auto":
        return torch.bfloat16 if cpu_supports_bf16() and bf16_deep_fault() is None else None
    fault = bf16_deep_fault()  # bf16 asked for explicitly: honoured even where it is emulated, if right
    if fault is not None:
        raise StereoRiskError(f"bf16 training refused: {fault}; train in fp32 with `amp=off`")
    return torch.bfloat16


def precision_note(amp: str, device: torch.device) -> str | None:
    """A line saying how a CPU run that has bf16 (or asks for it) departs from plain bf16, else None:
    fp32 (``amp=auto`` where the deeper volumes are wrong too), or bf16 with the shallow Conv3d
    layers in fp32 (:func:`guard_shallow_conv3d`)."""
    if device.type != "cpu" or amp not in ("auto", "bf16") or (amp == "auto" and not cpu_supports_bf16()):
        return None
    fault = bf16_backward_fault()
    if fault is None:
        return None
    deep = bf16_deep_fault()
    if deep is not None:
        return f"training in fp32, not bf16: {deep}"
    return (f"training in bf16 with each Conv3d on a volume of depth {SHALLOW_DEPTH} or less in fp32: {fault}; "
            "deeper volumes are right")
