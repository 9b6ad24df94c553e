"""Verification of exported models against PyTorch eager, gated on pixel metrics.

A bisection decision that flips between two runtimes moves that pixel by a whole bracket step, so
the gate is on the share of pixels off by more than 1 px (must be 0) and the 99.9th percentile of
the absolute difference (<= 0.05 px for fp32), not on the maximum.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from stereorisk.model import StereoRisk

from stereorisk.runtime import open_exported

from .exporters import example_inputs

GATE_P999 = 0.05  # px
GATE_BAD1 = 0.0  # %
# An fp16 export (CUDA) is compared with the fp32 eager model: its 3-digit convolutions move some
# bisection decisions, so it is gated on the share of pixels off by > 1 px only.
GATE_FP16_BAD1 = 1.0  # %


@dataclass
class Check:
    """One verified size: differences between the exported model and eager, in pixels."""

    fmt: str
    height: int
    width: int
    max_diff: float
    mean_diff: float
    p999: float
    bad1: float  # percent of pixels with |diff| > 1 px
    batch: int = 1
    error: str = ""  # the runtime's error where the exported model could not run at this size
    precision: str = "fp32"
    output: str = "disparity"  # or "risk" (px too, same gate)

    @property
    def passed(self) -> bool:
        if self.error:
            return False
        if self.precision in ("fp16", "bf16"):  # the same 1 % gate for both half-precision formats
            return self.bad1 <= GATE_FP16_BAD1
        return self.bad1 <= GATE_BAD1 and self.p999 <= GATE_P999


def read_metadata(path: str | Path) -> dict[str, str]:
    """The stereorisk metadata of an exported ``.onnx``, ``.ts`` or ``.pt2`` file."""
    path = Path(path)
    if path.suffix == ".onnx":  # metadata alone, without building an inference session
        import onnx

        return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
    return open_exported(path).meta


def _measured(fmt: str, height: int, width: int, diff: np.ndarray, *, batch: int, precision: str, output: str) -> Check:
    """The :class:`Check` of absolute differences ``diff`` (px) for one output."""
    return Check(fmt, height, width, float(diff.max()), float(diff.mean()), float(np.percentile(diff, 99.9)),
                 100.0 * float((diff > 1.0).mean()), batch=batch, precision=precision, output=output)


def verify(path: str | Path, reference: StereoRisk, sizes: list[tuple[int, int, int]], input_dtype: str = "float32",
           seed: int = 0, device: str = "cpu") -> list[Check]:
    """Run the exported model and ``reference`` (eval mode, same iterations) on random pairs.

    ``sizes``: ``(batch, height, width)`` per check; one :class:`Check` per size and output (the
    ``risk`` output too when the file has it; ``reference.return_risk`` must match). A size the
    exported model cannot run at (a frozen dimension) is a failed check carrying the runtime's
    error, not an exception.
    """
    path = Path(path)
    if path.suffix == ".onnx" and device == "cpu":  # the file's own check, once (not again per backend)
        import onnx

        onnx.checker.check_model(str(path), full_check=True)
    opened = open_exported(path, device=device)
    precision = opened.meta.get("precision", "fp32")
    checks = []
    fmt = path.suffix.lstrip(".") + (f"@{device}" if device != "cpu" else "")  # e.g. onnx@openvino
    for k, (b, h, w) in enumerate(sizes):
        left, right = example_inputs(h, w, input_dtype, batch=b, seed=seed + 1 + k)
        with torch.no_grad():
            ref = reference(left, right)
        refs = dict(zip(opened.outputs, (ref if isinstance(ref, tuple) else (ref,))))
        try:
            got = opened.run_all(left.numpy(), right.numpy())
        except Exception as exc:  # noqa: BLE001 - any runtime failure is a verification failure
            msg = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
            checks += [Check(fmt, h, w, *(float("inf"),) * 3, 100.0, batch=b, error=msg, precision=precision, output=name)
                       for name in opened.outputs]
            continue
        for name in opened.outputs:
            diff = np.abs(np.asarray(got[name], np.float64) - refs[name].numpy())
            checks.append(_measured(fmt, h, w, diff, batch=b, precision=precision, output=name))
    return checks


def verify_bf16(path: str | Path, reference: StereoRisk, height: int, width: int, scenes: int = 2,
                seed: int = 4242) -> list[Check]:
    """OpenVINO bf16 (``--device openvino --precision bf16``) against the fp32 eager model on
    synthetic scenes at ``height`` x ``width``: one :class:`Check` per output, gated at bad-1px <= 1 %.

    Scenes, not the random pairs of :func:`verify`: on noise the network's distributions are flat, so
    bf16's small changes move many bisection decisions (2 % of pixels on the shipped model) where a
    textured scene moves 0.35 %; the gate is about what a camera sees.
    """
    from stereorisk.data import SyntheticStereo

    opened = open_exported(path, device="openvino", precision="bf16")
    diffs: dict[str, list[np.ndarray]] = {name: [] for name in opened.outputs}
    for s in SyntheticStereo(scenes, seed=seed, height=height, width=width, max_disp=float(reference.cfg.max_disp)):
        left, right = (torch.from_numpy(np.ascontiguousarray(s[k].transpose(2, 0, 1)[None], np.float32)) for k in ("left", "right"))
        with torch.no_grad():
            ref = reference(left, right)
        refs = dict(zip(opened.outputs, ref if isinstance(ref, tuple) else (ref,)))
        got = opened.run_all(left.numpy(), right.numpy())
        for name in opened.outputs:
            diffs[name].append(np.abs(np.asarray(got[name], np.float64) - refs[name].numpy()).ravel())
    fmt = f"{Path(path).suffix.lstrip('.')}@openvino-bf16"
    return [_measured(fmt, height, width, np.concatenate(parts), batch=1, precision="bf16", output=name)
            for name, parts in diffs.items()]
