"""Devices and providers: which backend runs a model here (``auto | cpu | cuda | tensorrt |
openvino``), and building an onnxruntime session or an OpenVINO runner on it.

onnxruntime falls back to the CPU *silently* when its CUDA provider cannot load (no GPU, or
CUDA/cuDNN libraries missing), so the providers a session really got are checked after it is
created; a device that cannot be had is a :class:`DeviceError` with one line saying what to do.
Imports no torch at module level (``torch_device`` and ``cpu_supports_bf16`` import it when called).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
from pathlib import Path
from typing import Any

from stereorisk.errors import StereoRiskError
from stereorisk.runtime.ov_backend import openvino_core


PRECISIONS = ("fp32", "bf16", "int8")  # --precision: bf16 runs the network layers in bf16, FP32_PARTS in fp32; int8 an INT8 export
DEVICES = ("auto", "cpu", "cuda", "tensorrt", "openvino")

CUDA_EXTRA_HINT = "pip install 'stereorisk[cuda]'"
# The onnxruntime builds on PyPI: each installs the one `onnxruntime` module, so two of them write
# over each other's files (and uninstalling either breaks the other). The package's extras pick one:
# `cpu` (onnxruntime) or `gpu` / `cuda` (onnxruntime-gpu), never both.
ORT_WHEELS = ("onnxruntime", "onnxruntime-gpu", "onnxruntime-openvino", "onnxruntime-directml")
RUNTIME_EXTRA_HINT = "pip install 'stereorisk[cpu]' (or 'stereorisk[gpu]' on a machine with an NVIDIA GPU)"
OPENVINO_EXTRA_HINT = "pip install 'stereorisk[openvino]'"
# TensorRT builds an engine per input shape (minutes for a large network): cached on disk so it
# happens once per shape and machine.
TENSORRT_CACHE = Path.home() / ".cache" / "stereorisk" / "tensorrt"

# CUDA provider options: HEURISTIC picks cuDNN convolution algorithms without benchmarking each
# new input shape (EXHAUSTIVE re-benchmarks on every KITTI image size, seconds per new size);
# kSameAsRequested grows the arena by what is asked, not by powers of two, which wastes less memory
# when image sizes vary from frame to frame.
CUDA_OPTIONS = {"cudnn_conv_algo_search": "HEURISTIC", "arena_extend_strategy": "kSameAsRequested"}


class DeviceError(StereoRiskError, RuntimeError):
    """The requested device is not available; the message says why and what to do."""


def check_device(device: str) -> None:
    if device not in DEVICES:
        raise DeviceError(f"`device` must be one of {', '.join(DEVICES)}, got {device!r}")


def torch_device(device: str):
    """The ``torch.device`` for ``auto|cpu|cuda``; ``cuda`` without a usable GPU is a :class:`DeviceError`."""
    check_device(device)
    if device in ("tensorrt", "openvino"):
        raise DeviceError(f"`device` {device} runs exported .onnx models; export the checkpoint first "
                          "(stereorisk export --onnx --dynamic) or use `device` cpu / cuda")
    import torch

    if device == "cuda" and not torch.cuda.is_available():
        raise DeviceError("`device` cuda: this PyTorch has no usable CUDA GPU (CPU build or no driver); "
                          "use `device` cpu, or install a CUDA build of torch")
    return torch.device("cuda" if device != "cpu" and torch.cuda.is_available() else "cpu")


def cpu_supports_bf16() -> bool:
    """Whether this CPU runs bf16 matmuls/convolutions natively in PyTorch (AVX512-BF16 or AMX,
    through oneDNN); imports torch."""
    import torch

    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a build without oneDNN
        return False


def openvino_available() -> bool:
    """Whether the OpenVINO runtime is installed and sees a CPU (``stereorisk[openvino]``)."""
    return openvino_core() is not None


def openvino_bf16_available() -> bool:
    """Whether OpenVINO is installed and its CPU runs bf16 natively (AMX / AVX512-BF16)."""
    core = openvino_core()
    return core is not None and "BF16" in core.get_property("CPU", "OPTIMIZATION_CAPABILITIES")


def _intel_cpu() -> bool:
    try:
        return "GenuineIntel" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


def _nvidia_gpu_possible() -> bool:
    """False where there is certainly no NVIDIA driver (Linux without /dev/nvidia0): saves ``auto``
    two sessions that would fall back to the CPU (onnxruntime-gpu lists its GPU providers anyway)."""
    import sys

    return not sys.platform.startswith("linux") or Path("/dev/nvidia0").exists() or Path("/proc/driver/nvidia/version").exists()


def device_candidates(device: str) -> list[str]:
    """The backends to try for ``device``, in order. ``auto``: ``tensorrt`` and ``cuda`` where
    onnxruntime has the provider (and a GPU may be present), then ``openvino`` where it is installed
    on an Intel CPU (about 2x onnxruntime's CPU provider on this network, docs/benchmark.md), then
    ``cpu``; the first that starts is used. Any other value is the only candidate."""
    check_device(device)
    if device != "auto":
        return [device]
    try:
        import onnxruntime as ort

        available = ort.get_available_providers() if _nvidia_gpu_possible() else []
    except ImportError:
        available = []
    out = [d for d, p in (("tensorrt", "TensorrtExecutionProvider"), ("cuda", "CUDAExecutionProvider")) if p in available]
    if _intel_cpu() and openvino_available():
        out.append("openvino")
    return out + ["cpu"]


def tensorrt_cache_dir(model: Path | bytes) -> Path:
    """The TensorRT engine cache of one model: a folder named by the SHA-256 of its bytes.
    onnxruntime names cached engines by the graph's structure (reported upstream: not by its
    weights), so two exports of one architecture sharing a folder could share an engine."""
    data = model if isinstance(model, bytes) else Path(model).read_bytes()
    return TENSORRT_CACHE / hashlib.sha256(data).hexdigest()[:32]


@functools.cache
def onnxruntime_wheels() -> tuple[str, ...]:
    """The onnxruntime distributions installed here (:data:`ORT_WHEELS`), read from their metadata."""
    from importlib import metadata

    found = []
    for name in ORT_WHEELS:
        try:
            metadata.distribution(name)
        except metadata.PackageNotFoundError:
            continue
        found.append(name)
    return tuple(found)


def import_onnxruntime():
    """``import onnxruntime``, or a :class:`DeviceError` (one line, what to install) where it is
    missing or where two of its builds are installed over each other."""
    wheels = onnxruntime_wheels()
    if len(wheels) > 1:
        raise DeviceError(f"{' and '.join(wheels)} are both installed, and each writes the same onnxruntime module "
                          f"over the other: pip uninstall -y {' '.join(wheels)}, then {RUNTIME_EXTRA_HINT}")
    try:
        import onnxruntime as ort
    except ImportError:
        raise DeviceError(f"onnxruntime, which runs .onnx models, is not installed: {RUNTIME_EXTRA_HINT}") from None
    return ort


def ort_session(model: Path | bytes, device: str = "cpu", threads: int | None = None, fp16: bool = True):
    """An onnxruntime session for a model file or its bytes on the requested device; returns
    ``(session, provider)``."""
    ort = import_onnxruntime()

    check_device(device)
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # A run-time failure is raised (and reported in one line by ModelRunError); onnxruntime's own
    # logger would print it first, with a C++ source location, on stderr.
    opts.log_severity_level = 4
    if threads:
        opts.intra_op_num_threads = threads
    available = ort.get_available_providers()
    if device == "tensorrt" and "TensorrtExecutionProvider" not in available:
        raise DeviceError(f"`device` tensorrt: this onnxruntime ({ort.__version__}) has no TensorRT execution provider; "
                          f"install onnxruntime-gpu in place of onnxruntime, with TensorRT 10 ({CUDA_EXTRA_HINT} "
                          "and the tensorrt wheels), "
                          "or use `device` cuda or `device` cpu")
    want_cuda = device in ("cuda", "tensorrt") or (device == "auto" and "CUDAExecutionProvider" in available)
    if device == "cuda" and "CUDAExecutionProvider" not in available:
        raise DeviceError(f"`device` cuda: this onnxruntime ({ort.__version__}) has no CUDA execution provider "
                          f"(the CPU-only build): pip uninstall -y onnxruntime, then {CUDA_EXTRA_HINT} (onnxruntime-gpu "
                          "and the CUDA libraries, Linux x86-64), or use `device` cpu")
    providers: list = ["CPUExecutionProvider"]
    if want_cuda:
        providers.insert(0, ("CUDAExecutionProvider", CUDA_OPTIONS))
        if hasattr(ort, "preload_dlls"):  # finds CUDA/cuDNN installed as pip wheels (stereorisk[cuda])
            # It prints a line per library it cannot find; a missing library shows up as the
            # provider check below, with one message that says what to do.
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                try:
                    ort.preload_dlls()
                except Exception:  # noqa: BLE001
                    pass
    if device == "tensorrt":
        cache = tensorrt_cache_dir(model)
        cache.mkdir(parents=True, exist_ok=True)
        # fp16 engines: TensorRT keeps layers whose inputs need fp32 (the sampling grid) in fp32 itself.
        providers.insert(0, ("TensorrtExecutionProvider", {"trt_fp16_enable": fp16, "trt_engine_cache_enable": True,
                                                          "trt_engine_cache_path": str(cache)}))
    # onnxruntime logs its own multi-line errors when the CUDA provider cannot load; ours is below.
    ort.set_default_logger_severity(4 if want_cuda else 3)
    try:
        # onnxruntime's Python layer prints "EP Error ... Falling back" blocks itself when a GPU
        # provider fails to start; the provider checks below say it in one line instead.
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            # No constant folding: it computes inside InferenceSession(), where neither the CPU-time
            # nor the address-space bound of a run applies (stereorisk exports come folded: measured
            # no slower, docs/safety.md).
            sess = ort.InferenceSession(model if isinstance(model, bytes) else str(model), sess_options=opts,
                                        providers=providers, disabled_optimizers=["ConstantFolding"])
    finally:
        ort.set_default_logger_severity(2)
    got = sess.get_providers()[0]
    if device == "tensorrt" and got != "TensorrtExecutionProvider":
        raise DeviceError("`device` tensorrt: onnxruntime could not start its TensorRT provider (no NVIDIA GPU, or the "
                          "TensorRT 10 libraries not found); use `device` cuda or `device` cpu")
    if device == "cuda" and got != "CUDAExecutionProvider":
        raise DeviceError("`device` cuda: onnxruntime could not start its CUDA provider (no NVIDIA GPU or driver, "
                          f"or CUDA 13 / cuDNN 9 libraries not found: {CUDA_EXTRA_HINT}); "
                          "use `device` cpu or `device` auto")
    return sess, got


def openvino_min_side(config: dict[str, Any]) -> int:
    """The smallest padded side (px) OpenVINO runs a network of ``config`` at: it refuses a pooling
    window larger than its input, where onnxruntime and torch (ceil_mode) average one cell, so the
    pyramid pooling at 1/4 resolution needs 4 x its largest pool (256 px for every preset)."""
    from stereorisk.config import ModelConfig

    return 4 * max(config.get("spp_pools") or ModelConfig().spp_pools)


def openvino_model(data: bytes, precision: str = "fp32", threads: int | None = None):
    """An OpenVINO (CPU) runner of ONNX bytes, fp32 or bf16 (:mod:`stereorisk.runtime.ov_backend`); returns
    ``(run_outputs, provider, names)``; a :class:`DeviceError` when OpenVINO cannot run it here."""
    if openvino_core() is None:
        try:
            import openvino  # noqa: F401
        except ImportError:
            raise DeviceError(f"`device` openvino: OpenVINO is not installed: {OPENVINO_EXTRA_HINT}, "
                              "or use `device` cpu") from None
        raise DeviceError("`device` openvino: OpenVINO sees no CPU device; use `device` cpu")
    if precision == "bf16" and not openvino_bf16_available():
        raise DeviceError("`precision` bf16: this CPU has no native bf16 (AMX or AVX512-BF16); use `precision` fp32")
    from stereorisk.runtime.ov_backend import openvino_model as build  # lazily: the runner classes, when used

    return build(data, precision, threads)
