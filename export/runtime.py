"""Open an exported model file once: its stereorisk metadata, a callable that runs it, and the
device it got.

Device choice (``device``): ``cpu``; ``cuda`` (an error when CUDA cannot be had); ``auto`` (CUDA
when available, else CPU). onnxruntime falls back to CPU *silently* when its CUDA provider cannot
load (no GPU, or CUDA/cuDNN libraries missing), so the providers a session really got are checked
after it is created.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

Runner = Callable[[torch.Tensor, torch.Tensor], np.ndarray]
# (left, right, output names) -> {name: array}
OutputsRunner = Callable[[torch.Tensor, torch.Tensor, "tuple[str, ...]"], "dict[str, np.ndarray]"]
DEVICES = ("auto", "cpu", "cuda")

# CUDA provider options: HEURISTIC picks cuDNN convolution algorithms without benchmarking each
# new input shape (EXHAUSTIVE re-benchmarks on every KITTI image size, seconds per new size);
# kSameAsRequested grows the arena by what is asked, not by powers of two, which wastes less memory
# when image sizes vary from frame to frame.
CUDA_OPTIONS = {"cudnn_conv_algo_search": "HEURISTIC", "arena_extend_strategy": "kSameAsRequested"}


class DeviceError(RuntimeError):
    """The requested device is not available; the message says why and what to do."""


@dataclass
class Opened:
    """An exported model ready to run: ``run(left, right)`` -> float32 disparity ``[B,H,W]`` numpy;
    ``run_all(left, right)`` -> ``{name: array}`` for every output (``disparity``, and ``risk`` [B,H,W]
    px when exported with ``--risk``)."""

    meta: dict[str, str]
    run_outputs: OutputsRunner
    provider: str  # e.g. "CPUExecutionProvider", "CUDAExecutionProvider", "torch cpu", "torch cuda"
    outputs: tuple[str, ...] = ("disparity",)

    def run(self, left: torch.Tensor, right: torch.Tensor) -> np.ndarray:
        # Only the disparity is fetched: onnxruntime then skips the risk output's copy.
        return self.run_outputs(left, right, ("disparity",))["disparity"]

    def run_all(self, left: torch.Tensor, right: torch.Tensor) -> dict[str, np.ndarray]:
        return self.run_outputs(left, right, self.outputs)


def check_device(device: str) -> None:
    if device not in DEVICES:
        raise DeviceError(f"--device must be one of {', '.join(DEVICES)}, got {device!r}")


def torch_device(device: str) -> torch.device:
    """The torch device for ``auto|cpu|cuda``; ``cuda`` without a usable GPU is a :class:`DeviceError`."""
    check_device(device)
    if device == "cuda" and not torch.cuda.is_available():
        raise DeviceError("--device cuda: this PyTorch has no usable CUDA GPU (CPU build or no driver); "
                          "use --device cpu, or install a CUDA build of torch")
    return torch.device("cuda" if device != "cpu" and torch.cuda.is_available() else "cpu")


def ort_session(path: Path, device: str = "cpu", threads: int | None = None):
    """An onnxruntime session on the requested device; returns ``(session, provider)``."""
    import onnxruntime as ort

    check_device(device)
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads:
        opts.intra_op_num_threads = threads
    available = ort.get_available_providers()
    want_cuda = device == "cuda" or (device == "auto" and "CUDAExecutionProvider" in available)
    if device == "cuda" and "CUDAExecutionProvider" not in available:
        raise DeviceError(f"--device cuda: this onnxruntime ({ort.__version__}) has no CUDA execution provider "
                          "(the CPU-only build); on Linux x86-64 'pip install stereorisk' brings onnxruntime-gpu, "
                          "elsewhere use --device cpu")
    providers: list = ["CPUExecutionProvider"]
    if want_cuda:
        providers.insert(0, ("CUDAExecutionProvider", CUDA_OPTIONS))
        if hasattr(ort, "preload_dlls"):  # finds CUDA/cuDNN installed as pip wheels (stereorisk[cuda])
            try:
                ort.preload_dlls()
            except Exception:  # noqa: BLE001 - a missing library shows up as the fallback below
                pass
    # onnxruntime logs its own multi-line errors when the CUDA provider cannot load; ours is below.
    ort.set_default_logger_severity(4 if want_cuda else 3)
    try:
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=providers)
    finally:
        ort.set_default_logger_severity(2)
    got = sess.get_providers()[0]
    if device == "cuda" and got != "CUDAExecutionProvider":
        raise DeviceError("--device cuda: onnxruntime could not start its CUDA provider (no NVIDIA GPU or driver, "
                          "or CUDA 13 / cuDNN 9 libraries not found: pip install 'stereorisk[cuda]'); "
                          "use --device cpu or --device auto")
    return sess, got


def open_exported(path: str | Path, *, full_check: bool = False, device: str = "cpu", threads: int | None = None,
                  validate: Callable[[dict[str, str]], None] | None = None) -> Opened:
    """Open an ``.onnx`` (onnxruntime), ``.ts`` (TorchScript) or ``.pt2`` (torch.export) file.

    ``run(left, right)`` takes ``[B,3,H,W]`` tensors in 0-255, casts them to the file's input dtype
    and returns float32 disparity ``[B,H,W]`` (input-resolution pixels) as numpy. ONNX files pass
    ``onnx.checker`` before a session is created (``full_check`` adds shape inference);
    ``validate(metadata)``, if given, runs before any session is built and may raise to refuse the file.
    """
    path = Path(path)
    if path.suffix == ".onnx":
        import onnx

        proto = onnx.load(str(path), load_external_data=False)
        onnx.checker.check_model(str(path), full_check=full_check)
        meta = {p.key: p.value for p in proto.metadata_props}
        del proto
        if validate is not None:
            validate(meta)
        sess, provider = ort_session(path, device, threads)
        np_dtype = np.uint8 if meta.get("input_dtype") == "uint8" else np.float32
        names = tuple(o.name for o in sess.get_outputs())

        def run_outputs(left: torch.Tensor, right: torch.Tensor, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
            feeds = {"left": left.cpu().numpy().astype(np_dtype), "right": right.cpu().numpy().astype(np_dtype)}
            return dict(zip(wanted, sess.run(list(wanted), feeds)))

        return Opened(meta, run_outputs, provider, names)
    extra = {"stereorisk.json": ""}
    dev = torch_device(device)
    if path.suffix == ".ts":
        module = torch.jit.load(str(path), map_location=dev, _extra_files=extra)
    elif path.suffix == ".pt2":
        module = torch.export.load(str(path), extra_files=extra).module().to(dev)
    else:
        raise ValueError(f"{path}: unknown exported-model type {path.suffix!r}")
    meta = json.loads(extra["stereorisk.json"] or "{}")
    if validate is not None:
        validate(meta)
    dtype = torch.uint8 if meta.get("input_dtype") == "uint8" else torch.float32
    if threads:
        torch.set_num_threads(threads)

    names = tuple(meta.get("outputs", "disparity").split(","))

    def run_torch(left: torch.Tensor, right: torch.Tensor, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
        with torch.no_grad():  # a traced module computes every output; only the wanted ones are copied
            out = module(left.to(dev, dtype), right.to(dev, dtype))
        out = out if isinstance(out, (tuple, list)) else (out,)
        return {n: t.cpu().numpy() for n, t in zip(names, out) if n in wanted}

    return Opened(meta, run_torch, f"torch {dev.type}", names)
