"""``stereorisk train --dry-run``: what one device needs to train a recipe, measured with one step.

One optimizer step (forward under the recipe's autocast, backward, AdamW update, so the optimizer
state exists) on random images at the recipe's crop and per-device batch, with its activation
checkpointing. Peak memory: on CUDA ``torch.cuda.max_memory_allocated`` (what the caching allocator
handed out; ``nvidia-smi`` shows a little more, the reserved pool); on a CPU the process's resident
high-water mark (``VmHWM``, reset before the step), which includes the Python and PyTorch runtime.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch

from stereorisk.train.recipes import Recipe

_STATUS = Path("/proc/self/status")


def process_memory_kib(field: str = "VmRSS") -> int | None:
    """``VmRSS`` (resident now) / ``VmHWM`` (resident peak) of this process in KiB (Linux), None elsewhere."""
    try:
        for line in _STATUS.read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_cpu_peak() -> bool:
    """Reset the resident high-water mark (Linux >= 4.0: ``echo 5 > /proc/self/clear_refs``)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def dry_run(recipe: Recipe, devices: int = 1, device: str | None = None) -> dict[str, Any]:
    """Measure one training step of ``recipe`` on one of ``devices`` processes.

    Returns ``device``, ``devices``, ``global_batch``, ``per_device_batch``, ``grad_accum``, ``crop``
    (H, W px), ``amp`` (the autocast dtype or fp32), ``activation_checkpointing``, ``peak_bytes`` (the
    device's peak during the step; CPU: the whole process), ``before_bytes`` (held before the step:
    weights, runtime), ``step_seconds`` (one micro-batch forward + backward + update) and
    ``parameters``.
    """
    from stereorisk.nn.networks import network_from_config
    from stereorisk.train.loop import _optimisation_step, optimisation

    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    micro = recipe.per_device_batch(devices)
    model = network_from_config(recipe.model_config()).to(dev).train()
    model.activation_checkpointing = recipe.activation_checkpointing
    opt, sched, amp_dtype, scaler = optimisation(model, recipe, dev)
    h, w = recipe.crop
    gen = torch.Generator().manual_seed(0)
    batch = {
        "left": torch.randint(0, 256, (micro, 3, h, w), dtype=torch.uint8, generator=gen),
        "right": torch.randint(0, 256, (micro, 3, h, w), dtype=torch.uint8, generator=gen),
        "disp": torch.rand(micro, h, w, generator=gen) * 0.9 * model.cfg.max_disp + 0.5,
        "valid": torch.ones(micro, h, w, dtype=torch.bool),
    }
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
        torch.cuda.reset_peak_memory_stats(dev)
        before = torch.cuda.memory_allocated(dev)
    else:
        before = (process_memory_kib("VmRSS") or 0) * 1024
        _reset_cpu_peak()
    t0 = time.perf_counter()
    _optimisation_step(model, model, [batch], recipe, dev, amp_dtype, opt, scaler, sched)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
        peak = torch.cuda.max_memory_allocated(dev)
    else:
        hwm = process_memory_kib("VmHWM")
        if hwm is None:  # not Linux: the lifetime peak (ru_maxrss is KiB on Linux, bytes on macOS)
            import resource
            import sys

            hwm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // (1024 if sys.platform == "darwin" else 1)
        peak = hwm * 1024
    seconds = time.perf_counter() - t0
    return {
        "device": str(dev), "devices": devices, "global_batch": recipe.batch_size, "per_device_batch": micro,
        "grad_accum": recipe.grad_accum, "crop": (h, w), "amp": str(amp_dtype).replace("torch.", "") if amp_dtype else "fp32",
        "activation_checkpointing": recipe.activation_checkpointing, "peak_bytes": int(peak),
        "before_bytes": int(before), "step_seconds": seconds,
        "parameters": sum(p.numel() for p in model.parameters()),
    }
