"""Running exported models: the file contract, devices and providers, and numpy padding.

Everything a deployment needs and nothing more: an ``.onnx`` model runs through onnxruntime with
numpy arrays end to end, and this module imports no torch (``.ts`` and ``.pt2`` files, which need
libtorch anyway, import it when opened).

- **The contract** an exported file carries (written by ``stereorisk.export`` through
  :func:`contract_metadata`, read and checked here by :func:`check_contract`): format name and
  version, input layout and dtype, output names, padding multiple, static size, head settings.
- **Devices** (``auto | cpu | cuda``): onnxruntime falls back to the CPU *silently* when its CUDA
  provider cannot load (no GPU, or CUDA/cuDNN libraries missing), so the providers a session really
  got are checked after it is created; ``cuda`` that cannot be had is a :class:`DeviceError`.
- **Padding**: images are replicate-padded on the right and bottom to a multiple of 32 and the
  prediction is cropped back, never resized (RAFT's InputPadder pattern, in numpy).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import math
import os
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Iterator
from typing import Any, Callable

import numpy as np

from stereorisk.config import ARCHS, HEADS, PAD_MULTIPLE
from stereorisk.limits import address_space_at_most  # re-exported
from stereorisk.messages import one_line
from stereorisk.runtime.ov_backend import openvino_core  # re-exported: the process's one OpenVINO Core

FORMAT = "stereorisk-model"
FORMAT_VERSION = 1
INPUT_LAYOUT = "NCHW RGB 0-255"
INPUTS = ("left", "right")
PRECISIONS = ("fp32", "bf16")  # --precision: bf16 runs the network layers in bf16, FP32_PARTS in fp32
DEVICES = ("auto", "cpu", "cuda", "tensorrt", "openvino")
EXPORTED_SUFFIXES = (".onnx", ".ts", ".pt2")
CUDA_EXTRA_HINT = "pip install 'stereorisk[cuda]'"
OPENVINO_EXTRA_HINT = "pip install 'stereorisk[openvino]'"
# TensorRT builds an engine per input shape (minutes for a large network): cached on disk so it
# happens once per shape and machine.
TENSORRT_CACHE = Path.home() / ".cache" / "stereorisk" / "tensorrt"

# CUDA provider options: HEURISTIC picks cuDNN convolution algorithms without benchmarking each
# new input shape (EXHAUSTIVE re-benchmarks on every KITTI image size, seconds per new size);
# kSameAsRequested grows the arena by what is asked, not by powers of two, which wastes less memory
# when image sizes vary from frame to frame.
CUDA_OPTIONS = {"cudnn_conv_algo_search": "HEURISTIC", "arena_extend_strategy": "kSameAsRequested"}

# (left, right, output names) -> {name: array}; inputs are float32 [B,3,H,W] 0-255 numpy arrays.
OutputsRunner = Callable[[np.ndarray, np.ndarray, "tuple[str, ...]"], "dict[str, np.ndarray]"]


class DeviceError(RuntimeError):
    """The requested device is not available; the message says why and what to do."""


# Address space an ONNX run may take beyond twice its estimate: the reader/writer threads' decoding,
# and the malloc arenas onnxruntime's worker threads reserve on their first allocations (64 MB of
# address space each, one per thread: so much per CPU core).
RUN_HEADROOM = (2 << 30) + (128 << 20) * (os.cpu_count() or 1)
# CPU time an ONNX run may take: CPU_FACTOR times the estimate of a stereorisk network of its
# contract (pair_cpu_seconds) plus CPU_FLOOR_S. A graph of allowed operators can still chain large
# MatMuls (a 2 KB file kept two cores busy for 44 s); stopped between two nodes once over. The
# factor covers CPUs several times slower than the one measured; STEREORISK_CPU_FACTOR raises it.
CPU_FACTOR = 10.0
CPU_FLOOR_S = 10.0


class ModelRunError(ValueError):
    """A model that passed every check and then failed inside its runtime (a graph whose nodes do
    not fit together at run time); the message is one line."""


class ContractError(ValueError):
    """An exported file whose metadata contract this version does not understand."""


# --- the contract ------------------------------------------------------------------------------

def contract_metadata(*, config: dict[str, Any], head: str, solver: str, kernel: str, sigma: float, max_disp: float,
                      iters: int, precision: str, outputs: tuple[str, ...], input_dtype: str, dynamic: bool,
                      size: tuple[int, int] | None, package_version: str, preset: str = "", recipe: str = "",
                      step: int | None = None, risk_scale: float = 1.0, arch: str = "stereorisk") -> dict[str, str]:
    """The string key/values an exported file carries (ONNX ``metadata_props``, TorchScript and pt2
    extra files). ``size``: the padded input size of a static export (ignored when ``dynamic``).
    ``arch``: the network (``stereorisk``, or a published one such as ``acvnet``).
    ``risk_scale``: the factor the runtime applies to the ``risk`` output (calibration; 1 = raw)."""
    if input_dtype not in ("float32", "uint8"):
        raise ValueError(f"input_dtype must be float32 or uint8, got {input_dtype!r}")
    return {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "package_version": package_version,
        "arch": arch,
        "preset": preset,
        "config": json.dumps(config, sort_keys=True),
        "max_disp": str(max_disp),
        "pad_multiple": str(PAD_MULTIPLE),
        "iters": str(iters),
        "sigma": str(sigma),
        "head": head,
        "solver": solver,
        "kernel": kernel,
        "input_layout": INPUT_LAYOUT,
        "input_dtype": input_dtype,
        "precision": precision,  # fp16: convolutions in fp16, sampling/softmax/risk head in fp32
        "inputs": ",".join(INPUTS),
        "outputs": ",".join(outputs),
        "dynamic": str(dynamic).lower(),
        # A static export runs at exactly this padded size (empty when dynamic).
        "height": "" if dynamic or size is None else str(size[0]),
        "width": "" if dynamic or size is None else str(size[1]),
        "recipe": recipe,
        "step": "" if step is None else str(step),
        "risk_scale": repr(float(risk_scale)),
    }


MAX_RISK_SCALE = 1000.0  # a calibration factor beyond this is a broken fit, not a calibration


def risk_scale_ok(value: float) -> bool:
    """A usable ``risk_scale`` (export metadata or checkpoint): finite, in ``(0, MAX_RISK_SCALE]``."""
    return math.isfinite(value) and 0 < value <= MAX_RISK_SCALE


ARCH_NAMES = ("stereorisk", *ARCHS)  # the networks an export may hold
MAX_ITERS = 64  # unrolled bisection steps: 11 resolve 192 px to 0.05 px; more only cost time
MAX_DISP_LIMIT = 1024.0  # px: no stereo benchmark or camera needs more
MAX_EXPORT_SIDE = 16384  # px, a static export's height/width
OUTPUT_NAMES = ("disparity", "risk")


def _parse(meta: dict[str, str], key: str, kind, ok, what: str, path, default=None):
    raw = meta.get(key)
    if raw is None and default is not None:
        return default
    try:
        value = kind(raw)
    except (TypeError, ValueError):
        value = None
    if value is None or not ok(value):
        raise ContractError(f"{path}: metadata field {key!r} is {raw!r}, expected {what}; re-export the model "
                            "with 'stereorisk export'")
    return value


def check_contract(meta: dict[str, str], path: str | Path) -> dict[str, Any]:
    """Refuse a file whose metadata this version cannot feed correctly (:class:`ContractError`);
    returns the contract's values parsed and range-checked (every field an export writes is typed,
    bounded and required, so a crafted file cannot hang, over-allocate or mislead a run)."""
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ContractError(f"{path}: not a stereorisk export (no '{FORMAT}' metadata); export it with 'stereorisk export'")
    meta = {str(k): v if isinstance(v, str) else None for k, v in meta.items()}
    raw_version = meta.get("format_version")
    if raw_version is None or not raw_version.isdigit() or int(raw_version) > FORMAT_VERSION \
            or meta.get("input_layout") != INPUT_LAYOUT:
        raise ContractError(f"{path}: model contract version {raw_version} is not one this "
                            "stereorisk understands; upgrade stereorisk or re-export the model")
    def finite(lo: float, hi: float):
        return lambda v: math.isfinite(v) and lo < v <= hi

    side = lambda v: v == "" or (v.isdigit() and 0 < int(v) <= MAX_EXPORT_SIDE and int(v) % PAD_MULTIPLE == 0)  # noqa: E731
    c: dict[str, Any] = {
        "input_dtype": _parse(meta, "input_dtype", str, lambda v: v in ("float32", "uint8"), "float32 or uint8", path),
        "inputs": _parse(meta, "inputs", str, lambda v: v == ",".join(INPUTS), "left,right", path),
        "outputs": _parse(meta, "outputs", lambda v: tuple(v.split(",")),
                          lambda v: v[0] == "disparity" and len(set(v)) == len(v) and set(v) <= set(OUTPUT_NAMES),
                          "disparity[,risk]", path),
        "iters": _parse(meta, "iters", int, lambda v: 0 <= v <= MAX_ITERS, f"an integer 0-{MAX_ITERS}", path),
        "max_disp": _parse(meta, "max_disp", float, finite(0, MAX_DISP_LIMIT), f"a number in (0, {MAX_DISP_LIMIT:g}] px", path),
        "sigma": _parse(meta, "sigma", float, finite(0, 100), "a positive bandwidth (px)", path),
        # older exports carry none: their risk output is raw (scale 1)
        "risk_scale": _parse(meta, "risk_scale", float, risk_scale_ok, f"a number in (0, {MAX_RISK_SCALE:g}]",
                             path, default=1.0),
        # older exports carry none: they are Stereo Risk networks
        "arch": _parse(meta, "arch", str, lambda v: v in ARCH_NAMES, " or ".join(ARCH_NAMES), path, default="stereorisk"),
        "head": _parse(meta, "head", str, lambda v: v in HEADS, " or ".join(HEADS), path),
        "solver": _parse(meta, "solver", str, lambda v: v in ("bisect", "exact"), "bisect or exact", path, default="bisect"),
        "pad_multiple": _parse(meta, "pad_multiple", int, lambda v: v == PAD_MULTIPLE, str(PAD_MULTIPLE), path),
        "dynamic": _parse(meta, "dynamic", str, lambda v: v in ("true", "false"), "true or false", path) == "true",
        "config": _parse(meta, "config", lambda v: json.loads(v) if len(v) < 100_000 else None,
                         lambda v: isinstance(v, dict), "a JSON object", path),
        "step": _parse(meta, "step", lambda v: -1 if v == "" else int(v), lambda v: v >= -1, "an integer or empty", path, default=-1),
        "height": _parse(meta, "height", str, side, f"empty or a multiple of {PAD_MULTIPLE} up to {MAX_EXPORT_SIDE}", path, default=""),
        "width": _parse(meta, "width", str, side, f"empty or a multiple of {PAD_MULTIPLE} up to {MAX_EXPORT_SIDE}", path, default=""),
    }
    if c["solver"] == "bisect" and c["head"] != "expectation" and c["iters"] < 1:
        raise ContractError(f"{path}: metadata field 'iters' is 0 for a bisection head; re-export the model")
    if not c["dynamic"] and not (c["height"] and c["width"]):
        raise ContractError(f"{path}: a static export without its height and width; re-export the model")
    c["size"] = (int(c["height"]), int(c["width"])) if not c["dynamic"] else None
    c["step"] = None if c["step"] < 0 else c["step"]
    for k in ("preset", "recipe", "precision", "kernel"):
        c[k] = meta.get(k) or None
    return c


# --- devices -------------------------------------------------------------------------------------

def check_device(device: str) -> None:
    if device not in DEVICES:
        raise DeviceError(f"--device must be one of {', '.join(DEVICES)}, got {device!r}")


def torch_device(device: str):
    """The ``torch.device`` for ``auto|cpu|cuda``; ``cuda`` without a usable GPU is a :class:`DeviceError`."""
    check_device(device)
    if device in ("tensorrt", "openvino"):
        raise DeviceError(f"--device {device} runs exported .onnx models; export the checkpoint first "
                          "(stereorisk export --onnx --dynamic) or use --device cpu / cuda")
    import torch

    if device == "cuda" and not torch.cuda.is_available():
        raise DeviceError("--device cuda: this PyTorch has no usable CUDA GPU (CPU build or no driver); "
                          "use --device cpu, or install a CUDA build of torch")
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


def ort_session(model: Path | bytes, device: str = "cpu", threads: int | None = None, fp16: bool = True):
    """An onnxruntime session for a model file or its bytes on the requested device; returns
    ``(session, provider)``."""
    import onnxruntime as ort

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
        raise DeviceError(f"--device tensorrt: this onnxruntime ({ort.__version__}) has no TensorRT execution provider; "
                          f"install onnxruntime-gpu with TensorRT 10 ({CUDA_EXTRA_HINT} and the tensorrt wheels), "
                          "or use --device cuda or --device cpu")
    want_cuda = device in ("cuda", "tensorrt") or (device == "auto" and "CUDAExecutionProvider" in available)
    if device == "cuda" and "CUDAExecutionProvider" not in available:
        raise DeviceError(f"--device cuda: this onnxruntime ({ort.__version__}) has no CUDA execution provider "
                          f"(the CPU-only build); on Linux x86-64 {CUDA_EXTRA_HINT} brings onnxruntime-gpu and "
                          "the CUDA libraries, elsewhere use --device cpu")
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
        raise DeviceError("--device tensorrt: onnxruntime could not start its TensorRT provider (no NVIDIA GPU, or the "
                          "TensorRT 10 libraries not found); use --device cuda or --device cpu")
    if device == "cuda" and got != "CUDAExecutionProvider":
        raise DeviceError("--device cuda: onnxruntime could not start its CUDA provider (no NVIDIA GPU or driver, "
                          f"or CUDA 13 / cuDNN 9 libraries not found: {CUDA_EXTRA_HINT}); "
                          "use --device cpu or --device auto")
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
            raise DeviceError(f"--device openvino: OpenVINO is not installed: {OPENVINO_EXTRA_HINT}, "
                              "or use --device cpu") from None
        raise DeviceError("--device openvino: OpenVINO sees no CPU device; use --device cpu")
    if precision == "bf16" and not openvino_bf16_available():
        raise DeviceError("--precision bf16: this CPU has no native bf16 (AMX or AVX512-BF16); use --precision fp32")
    from stereorisk.runtime.ov_backend import openvino_model as build  # noqa: PLC0415 - the runner classes, when used

    return build(data, precision, threads)


# --- opening a file ------------------------------------------------------------------------------

@dataclass
class Opened:
    """An exported model ready to run: ``run(left, right)`` with float32 ``[B,3,H,W]`` 0-255 numpy
    arrays -> float32 disparity ``[B,H,W]`` numpy; ``run_all`` -> ``{name: array}`` for every output
    (``disparity``, and ``risk`` [B,H,W] px when exported with ``--risk``)."""

    meta: dict[str, str]
    run_outputs: OutputsRunner
    provider: str  # e.g. "CPUExecutionProvider", "CUDAExecutionProvider", "torch cpu", "torch cuda"
    outputs: tuple[str, ...] = ("disparity",)
    contract: dict[str, Any] = field(default_factory=dict)  # check_contract's parsed values

    def run(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        # Only the disparity is fetched: onnxruntime then skips the risk output's copy.
        return self.run_outputs(left, right, ("disparity",))["disparity"]

    def run_all(self, left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
        return self.run_outputs(left, right, self.outputs)


def run_error(exc: BaseException, width: int, height: int, seconds: float | None, limit: int | None) -> ModelRunError:
    """The one-line error of a failed run: over its CPU time (``seconds``, where the bound fired),
    over its address space (``limit``, where the failure is an allocation), or the runtime's own."""
    if seconds:
        return ModelRunError(f"the model ran for more than {seconds:.0f} CPU seconds on a {width}x{height} pair, "
                             f"{CPU_FACTOR:g}x what a stereorisk network of its contract needs: not a stereorisk "
                             "export, refused (on a much slower CPU, raise STEREORISK_CPU_FACTOR)")
    if limit and ("alloc" in str(exc).lower() or isinstance(exc, MemoryError)):
        return ModelRunError(f"the model needed more than {limit / 1e9:.1f} GB for a {width}x{height} pair, more than a "
                             "stereorisk network of its contract: not a stereorisk export, refused")
    return ModelRunError(f"the model failed while running ({one_line(exc)}); a stereorisk export runs on any "
                         "pair of its sizes: re-export the model")


def _open_onnx(data: bytes, meta: dict[str, str], contract: dict[str, Any], device: str, threads: int | None,
               precision: str, np_dtype, auto: bool = False) -> Opened:
    """An :class:`Opened` ONNX model on one backend (``cpu``, ``cuda``, ``tensorrt`` or ``openvino``)."""
    if device == "openvino":
        run_ov, provider, names = openvino_model(data, precision, threads)
        smallest = openvino_min_side(contract.get("config", {}))
        fallback: list = []

        config = contract.get("config") if isinstance(contract.get("config"), dict) else None

        def run_outputs(left: np.ndarray, right: np.ndarray, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
            left, right = np.asarray(left).astype(np_dtype, copy=False), np.asarray(right).astype(np_dtype, copy=False)
            if min(left.shape[-2:]) >= smallest:
                if config is None:
                    return run_ov(left, right, wanted)
                # Compiling at the pair's size folds what depends on the size alone, then the run:
                # both under the bounds of an onnxruntime run (memory at OpenVINO's estimate).
                batch, _, h, w = left.shape
                limit = 2 * batch * pair_memory_bytes(config, h, w, "openvino") + RUN_HEADROOM
                seconds = run_cpu_seconds_at_most(config, h, w, batch)
                try:
                    with address_space_at_most(limit), cpu_seconds_at_most(seconds, run_ov.cancel) as over:
                        return run_ov(left, right, wanted)
                except Exception as exc:  # noqa: BLE001 - OpenVINO raises RuntimeError for every failure
                    raise run_error(exc, w, h, seconds if over else None, limit) from None
            if not auto:
                raise ValueError(f"--device openvino needs at least {smallest} px per side for this model (its pyramid "
                                 f"pooling), got {left.shape[-1]}x{left.shape[-2]} padded; use --device cpu or auto")
            if not fallback:  # auto: such a pair runs on onnxruntime's CPU provider instead
                fallback.append(ort_session(data, "cpu", threads)[0])
            return dict(zip(wanted, fallback[0].run(list(wanted), {"left": left, "right": right})))

        if auto:
            provider += f" (onnxruntime CPU below {smallest} px)"
        return Opened(meta, run_outputs, provider, names, contract)
    if precision != "fp32":
        raise DeviceError(f"--precision {precision}: onnxruntime runs an export in the precision it was exported in "
                          "(export --fp16 for CUDA); bf16 runs .pt checkpoints on a CPU with native bf16")
    import onnxruntime as ort

    sess, provider = ort_session(data, device, threads)
    names = tuple(o.name for o in sess.get_outputs())

    config = contract.get("config") if isinstance(contract.get("config"), dict) else None
    capped = config is not None and provider == "CPUExecutionProvider"

    def run_outputs(left: np.ndarray, right: np.ndarray, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
        feeds = {"left": np.asarray(left).astype(np_dtype, copy=False), "right": np.asarray(right).astype(np_dtype, copy=False)}
        # A graph that passed every check may still build tensors from the pair's shape (Shape ->
        # Expand, MatMul chains): on the CPU its run may take at most twice what a stereorisk
        # network of its contract needs at this size, plus headroom for the reader/writer threads.
        batch, _, h, w = feeds["left"].shape
        limit = 2 * batch * pair_memory_bytes(config, h, w) + RUN_HEADROOM if capped else None
        seconds = run_cpu_seconds_at_most(config, h, w, batch) if capped else None
        options = ort.RunOptions()
        try:
            with address_space_at_most(limit) if limit else contextlib.nullcontext(), \
                    cpu_seconds_at_most(seconds, lambda: setattr(options, "terminate", True)) as over:
                return dict(zip(wanted, sess.run(list(wanted), feeds, options)))
        except Exception as exc:  # noqa: BLE001 - onnxruntime's Fail, RuntimeException, InvalidArgument ...
            raise run_error(exc, w, h, seconds if over else None, limit) from None

    return Opened(meta, run_outputs, provider, names, contract)


def open_exported(path: str | Path, *, device: str = "cpu", threads: int | None = None, check: bool = True,
                  precision: str = "fp32", trusted: bool = False) -> Opened:
    """Open an ``.onnx`` (onnxruntime, no torch), ``.ts`` (TorchScript) or ``.pt2`` (torch.export) file.

    ``check``: refuse the file (:class:`ContractError`) unless its metadata passes :func:`check_contract`,
    and (ONNX) unless its graph is the contract's (:func:`~stereorisk.modelfile.check_onnx_graph`).
    Every file is checked by :mod:`stereorisk.modelfile` before a runtime reads it (a
    :class:`~stereorisk.modelfile.ModelFileError` when refused): no model file can run code.
    ``trusted``: open a ``.ts`` file, which cannot be checked (``--trust-model``; the exporter's
    own verification of the file it just wrote).
    """
    from stereorisk.modelfile import MAX_MODEL_BYTES, ModelFileError, check_onnx_graph, check_pt2, check_torchscript, scan_onnx

    path = Path(path)
    if path.stat().st_size > MAX_MODEL_BYTES:
        raise ModelFileError(f"{path}: {path.stat().st_size / 2**30:.1f} GiB is larger than any model stereorisk writes")
    if path.suffix == ".onnx":
        # Checked before onnxruntime sees it, and the session is built from the checked bytes.
        data = path.read_bytes()
        scan = scan_onnx(data)
        meta = scan.metadata
        contract = check_contract(meta, path) if check else {}
        if check:
            check_onnx_graph(scan, contract["input_dtype"], contract["outputs"])
        np_dtype = np.uint8 if meta.get("input_dtype") == "uint8" else np.float32
        candidates = device_candidates(device)
        if precision != "fp32" and device == "auto":
            candidates = [d for d in candidates if d != "cpu"]
        for i, dev in enumerate(candidates):
            try:
                return _open_onnx(data, meta, contract, dev, threads, precision, np_dtype, auto=device == "auto")
            except DeviceError:
                if i == len(candidates) - 1:
                    raise
        raise DeviceError(f"--precision {precision}: no backend here runs it")
    if path.suffix not in EXPORTED_SUFFIXES:
        raise ValueError(f"{path}: unknown exported-model type {path.suffix!r}")
    if path.suffix == ".ts":
        check_torchscript(path, trusted)  # before torch is imported: a refusal costs nothing
    import torch

    extra = {"stereorisk.json": ""}
    if device in ("tensorrt", "openvino") or (precision != "fp32" and path.suffix != ".ts"):
        raise DeviceError(f"--device {device} / --precision {precision} run .onnx exports (bf16: also .ts); a "
                          f"{path.suffix} file runs with torch on --device cpu or cuda in fp32")
    dev = torch_device(device)
    if path.suffix == ".ts":
        with warnings.catch_warnings():  # torch 2.1x warns that TorchScript is deprecated, at every load
            warnings.simplefilter("ignore", FutureWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(path), map_location=dev, _extra_files=extra)
    else:
        check_pt2(path)  # torch.export.load can execute code from the archive: refuse such files first
        module = torch.export.load(str(path), extra_files=extra).module().to(dev)
    try:
        meta = json.loads(extra["stereorisk.json"] or "{}")
    except ValueError:
        meta = {}
    contract = check_contract(meta, path) if check else {}
    dtype = torch.uint8 if meta.get("input_dtype") == "uint8" else torch.float32
    if threads:
        torch.set_num_threads(threads)
    names = tuple(meta.get("outputs", "disparity").split(","))

    bf16 = precision == "bf16"
    if bf16 and dev.type == "cpu" and not cpu_supports_bf16():
        raise DeviceError("--precision bf16: this CPU has no native bf16 (AMX or AVX512-BF16); use --precision fp32")

    def run_torch(left: np.ndarray, right: np.ndarray, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
        # bf16: autocast over the traced graph; its explicit fp32 casts (sampling, softmax, risk head)
        # stay, as in eager (bad-1px 0.03 % against fp32 on the shipped weights).
        with torch.no_grad(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            out = module(torch.as_tensor(np.asarray(left)).to(dev, dtype), torch.as_tensor(np.asarray(right)).to(dev, dtype))
        out = out if isinstance(out, (tuple, list)) else (out,)  # a traced module computes every output
        return {n: t.float().cpu().numpy() for n, t in zip(names, out) if n in wanted}

    return Opened(meta, run_torch, f"torch {dev.type}" + (" bf16" if bf16 else ""), names, contract)


# --- memory ------------------------------------------------------------------------------------

def _volume_elements(config: dict[str, Any]) -> float:
    """Cost-volume elements per input pixel: coarse hypotheses x channels at 1/4 resolution plus
    refined hypotheses x channels at 1/2 resolution (what dominates the network's activations)."""
    from stereorisk.config import ModelConfig

    if "arch" in config:  # ACVNet / GwcNet: the full-resolution probability volume and 64-channel 1/4 volumes
        planes = float(config.get("max_disp", 192))
        return planes + 64 * (planes / 4) / 16
    d = ModelConfig()
    g = lambda k: float(config.get(k, getattr(d, k)))  # noqa: E731
    return g("coarse_hypotheses") * g("coarse_channels") / 16 + g("fine_hypotheses") * g("fine_channels") / 4


def pair_memory_bytes(config: dict[str, Any], height: int, width: int, runtime: str = "onnxruntime") -> int:
    """Estimated peak memory (bytes) of one pair at ``height`` x ``width`` (input px, padded here).

    Calibrated on this project's CPU by peak RSS over two sizes per preset (bytes per padded pixel,
    onnxruntime: tiny 368, small 565; OpenVINO: small 1,410; PyTorch eager: tiny 2,070, small 4,980,
    paper 13,170) and rounded up: ``400 + 6 e`` for onnxruntime, 2.5x that for OpenVINO and
    ``min(2000 + 60 e, 16000)`` for PyTorch, ``e`` the cost-volume elements per pixel
    (:func:`_volume_elements`). ``runtime``: ``onnxruntime``, ``openvino`` or ``torch``.
    """
    hp, wp = Padding(height, width).padded
    e = _volume_elements(config)
    per_px = {"onnxruntime": 400 + 6 * e, "openvino": 2.5 * (400 + 6 * e)}.get(runtime, min(2000 + 60 * e, 16000))
    return int(hp * wp * per_px)


def pair_cpu_seconds(config: dict[str, Any], height: int, width: int) -> float:
    """Estimated CPU time (s, all threads) of one pair at ``height`` x ``width`` (input px, padded
    here) on onnxruntime's CPU provider: ``(2 + 0.6 e)`` us per padded pixel, ``e`` the cost-volume
    elements per pixel (:func:`_volume_elements`). Measured on an AVX2 AMD EPYC at 256x128-512x256,
    1 and 2 threads: 0.13-0.57 us per pixel per ``e`` (paper, small, tiny, ACVNet, GwcNet-gc)."""
    hp, wp = Padding(height, width).padded
    return hp * wp * (2.0 + 0.6 * _volume_elements(config)) * 1e-6


def run_cpu_seconds_at_most(config: dict[str, Any], height: int, width: int, batch: int = 1) -> float:
    """The CPU seconds an ONNX run of ``batch`` pairs may take before it is stopped (:data:`CPU_FACTOR`,
    or ``STEREORISK_CPU_FACTOR`` where set, times :func:`pair_cpu_seconds`, plus :data:`CPU_FLOOR_S`)."""
    try:
        factor = float(os.environ.get("STEREORISK_CPU_FACTOR", CPU_FACTOR))
    except ValueError:
        factor = CPU_FACTOR
    if not math.isfinite(factor) or factor < 1:
        factor = CPU_FACTOR
    return factor * batch * pair_cpu_seconds(config, height, width) + CPU_FLOOR_S


@contextlib.contextmanager
def cpu_seconds_at_most(seconds: float | None, stop: Callable[[], None]) -> Iterator[list[bool]]:
    """Call ``stop`` once this process has used ``seconds`` of CPU time (all threads) in the block;
    yields a list that holds True once it fired. ``stop`` sets an onnxruntime ``RunOptions``'
    terminate flag or cancels an OpenVINO request: both are checked between nodes, so one node
    runs to its end (its size is what :func:`address_space_at_most` bounds). ``seconds`` None: no bound."""
    fired: list[bool] = []
    if seconds is None:
        yield fired
        return
    done = threading.Event()
    start = time.process_time()

    def watch() -> None:
        while not done.wait(0.05):
            if time.process_time() - start > seconds:
                fired.append(True)
                stop()
                return

    watcher = threading.Thread(target=watch, name="stereorisk-cpu-bound", daemon=True)
    watcher.start()
    try:
        yield fired
    finally:
        done.set()
        watcher.join()


def available_memory_bytes() -> int | None:
    """Memory this process can still allocate: the least of the system's available memory, the
    cgroup's limit (containers) and the address-space limit (``ulimit -v``); None where unknown."""
    import os
    import resource

    limits = []
    try:
        with open("/proc/meminfo") as f:
            info = {ln.split(":")[0]: int(ln.split()[1]) * 1024 for ln in f if ln.split()[1:2] and ln.split()[1].isdigit()}
        limits.append(info["MemAvailable"])
    except (OSError, KeyError, ValueError, IndexError):
        pass
    try:
        top = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if top != "max":
            limits.append(int(top) - int(Path("/sys/fs/cgroup/memory.current").read_text()))
    except (OSError, ValueError):
        pass
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        try:
            with open(f"/proc/{os.getpid()}/status") as f:
                vm = next(int(ln.split()[1]) * 1024 for ln in f if ln.startswith("VmSize:"))
            limits.append(soft - vm)
        except (OSError, StopIteration, ValueError):
            limits.append(soft)
    return max(0, min(limits)) if limits else None


def check_memory(height: int, width: int, config: dict[str, Any], runtime: str, what: str = "this model") -> None:
    """A ``ValueError`` (one line: what is needed, what is free, what fits) when a pair of this size
    would not fit in the memory this process can get."""
    need, free = pair_memory_bytes(config, height, width, runtime), available_memory_bytes()
    if free is None or need <= free:
        return
    scale = math.sqrt(free / need) * 0.9
    fit_w, fit_h = max(MIN_SIZE, int(width * scale) // 32 * 32), max(MIN_SIZE, int(height * scale) // 32 * 32)
    raise ValueError(f"a {width}x{height} pair needs about {need / 1e9:.1f} GB with {what} ({runtime}), and "
                     f"{free / 1e9:.1f} GB is free: downscale the pair (about {fit_w}x{fit_h} fits) or use a "
                     "smaller model preset")


# --- inputs and padding ----------------------------------------------------------------------------

MIN_SIZE = 16  # px per side: smaller images carry too few pixels to match (they would be mostly padding)


def check_pair(left: np.ndarray, right: np.ndarray, min_width: int = MIN_SIZE) -> None:
    """A ``ValueError`` unless ``left``/``right`` ``[H,W,3]`` have one size of at least
    ``MIN_SIZE`` x ``min_width`` px (shared by every predictor, networks and SGBM alike)."""
    if left.shape != right.shape:
        raise ValueError(f"left image {left.shape[1]}x{left.shape[0]} and right image "
                         f"{right.shape[1]}x{right.shape[0]} differ in size; pass a rectified pair of equal size")
    h, w = left.shape[:2]
    if h < MIN_SIZE or w < max(MIN_SIZE, min_width):
        raise ValueError(f"image {w}x{h} is smaller than the minimum {max(MIN_SIZE, min_width)}x{MIN_SIZE}; "
                         "pass a larger rectified pair")


@dataclass(frozen=True)
class Padding:
    """Replicate padding on the right and bottom to a multiple (default 32); never resizes.

    Right/bottom padding keeps the top-left origin, so pixel coordinates (and disparities) of the
    original image are unchanged.
    """

    height: int
    width: int
    multiple: int = PAD_MULTIPLE

    @property
    def padded(self) -> tuple[int, int]:
        """``(H_pad, W_pad)``, the smallest multiples of ``multiple`` that hold the image."""
        return self.height + (-self.height) % self.multiple, self.width + (-self.width) % self.multiple

    def pad(self, image: np.ndarray) -> np.ndarray:
        """``[H,W,3]`` uint8 (or any dtype) -> float32 ``[1,3,H_pad,W_pad]``, edges replicated."""
        hp, wp = self.padded
        x = np.pad(np.asarray(image, np.float32), ((0, hp - self.height), (0, wp - self.width), (0, 0)), mode="edge")
        return np.ascontiguousarray(x.transpose(2, 0, 1)[None])

    def crop(self, x: np.ndarray) -> np.ndarray:
        """``[..., H_pad, W_pad]`` -> ``[..., H, W]`` (explicit slices: padding 0 is safe)."""
        return x[..., : self.height, : self.width]
