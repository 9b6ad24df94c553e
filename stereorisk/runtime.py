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
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .config import PAD_MULTIPLE

FORMAT = "stereorisk-model"
FORMAT_VERSION = 1
INPUT_LAYOUT = "NCHW RGB 0-255"
INPUTS = ("left", "right")
DEVICES = ("auto", "cpu", "cuda")
EXPORTED_SUFFIXES = (".onnx", ".ts", ".pt2")
CUDA_EXTRA_HINT = "pip install 'stereorisk[cuda]'"

# CUDA provider options: HEURISTIC picks cuDNN convolution algorithms without benchmarking each
# new input shape (EXHAUSTIVE re-benchmarks on every KITTI image size, seconds per new size);
# kSameAsRequested grows the arena by what is asked, not by powers of two, which wastes less memory
# when image sizes vary from frame to frame.
CUDA_OPTIONS = {"cudnn_conv_algo_search": "HEURISTIC", "arena_extend_strategy": "kSameAsRequested"}

# (left, right, output names) -> {name: array}; inputs are float32 [B,3,H,W] 0-255 numpy arrays.
OutputsRunner = Callable[[np.ndarray, np.ndarray, "tuple[str, ...]"], "dict[str, np.ndarray]"]


class DeviceError(RuntimeError):
    """The requested device is not available; the message says why and what to do."""


class ContractError(ValueError):
    """An exported file whose metadata contract this version does not understand."""


# --- the contract ------------------------------------------------------------------------------

def contract_metadata(*, config: dict[str, Any], head: str, solver: str, kernel: str, sigma: float, max_disp: float,
                      iters: int, precision: str, outputs: tuple[str, ...], input_dtype: str, dynamic: bool,
                      size: tuple[int, int] | None, package_version: str, preset: str = "", recipe: str = "",
                      step: int | None = None) -> dict[str, str]:
    """The string key/values an exported file carries (ONNX ``metadata_props``, TorchScript and pt2
    extra files). ``size``: the padded input size of a static export (ignored when ``dynamic``)."""
    if input_dtype not in ("float32", "uint8"):
        raise ValueError(f"input_dtype must be float32 or uint8, got {input_dtype!r}")
    return {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "package_version": package_version,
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
    }


def check_contract(meta: dict[str, str], path: str | Path) -> None:
    """Refuse a file whose metadata this version cannot feed correctly (:class:`ContractError`)."""
    if meta.get("format") != FORMAT:
        raise ContractError(f"{path}: not a stereorisk export (no '{FORMAT}' metadata); export it with 'stereorisk export'")
    try:
        version = int(meta.get("format_version", "0"))
    except ValueError:
        version = FORMAT_VERSION + 1
    if version > FORMAT_VERSION or meta.get("input_layout") != INPUT_LAYOUT:
        raise ContractError(f"{path}: model contract version {meta.get('format_version')} is not one this "
                            "stereorisk understands; upgrade stereorisk or re-export the model")
    if meta.get("input_dtype", "float32") not in ("float32", "uint8"):
        raise ContractError(f"{path}: unknown input dtype {meta.get('input_dtype')!r}; re-export the model")


# --- devices -------------------------------------------------------------------------------------

def check_device(device: str) -> None:
    if device not in DEVICES:
        raise DeviceError(f"--device must be one of {', '.join(DEVICES)}, got {device!r}")


def torch_device(device: str):
    """The ``torch.device`` for ``auto|cpu|cuda``; ``cuda`` without a usable GPU is a :class:`DeviceError`."""
    check_device(device)
    import torch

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
    # onnxruntime logs its own multi-line errors when the CUDA provider cannot load; ours is below.
    ort.set_default_logger_severity(4 if want_cuda else 3)
    try:
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=providers)
    finally:
        ort.set_default_logger_severity(2)
    got = sess.get_providers()[0]
    if device == "cuda" and got != "CUDAExecutionProvider":
        raise DeviceError("--device cuda: onnxruntime could not start its CUDA provider (no NVIDIA GPU or driver, "
                          f"or CUDA 13 / cuDNN 9 libraries not found: {CUDA_EXTRA_HINT}); "
                          "use --device cpu or --device auto")
    return sess, got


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

    def run(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        # Only the disparity is fetched: onnxruntime then skips the risk output's copy.
        return self.run_outputs(left, right, ("disparity",))["disparity"]

    def run_all(self, left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
        return self.run_outputs(left, right, self.outputs)


def open_exported(path: str | Path, *, device: str = "cpu", threads: int | None = None, check: bool = True) -> Opened:
    """Open an ``.onnx`` (onnxruntime, no torch), ``.ts`` (TorchScript) or ``.pt2`` (torch.export) file.

    ``check``: refuse the file (:class:`ContractError`) unless its metadata passes :func:`check_contract`.
    ONNX metadata is read from the session onnxruntime builds (the ``onnx`` package is not needed to
    run a model; ``stereorisk export`` runs ``onnx.checker`` on every file it writes).
    """
    path = Path(path)
    if path.suffix == ".onnx":
        sess, provider = ort_session(path, device, threads)
        meta = dict(sess.get_modelmeta().custom_metadata_map)
        if check:
            check_contract(meta, path)
        np_dtype = np.uint8 if meta.get("input_dtype") == "uint8" else np.float32
        names = tuple(o.name for o in sess.get_outputs())

        def run_outputs(left: np.ndarray, right: np.ndarray, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
            feeds = {"left": np.asarray(left).astype(np_dtype, copy=False), "right": np.asarray(right).astype(np_dtype, copy=False)}
            return dict(zip(wanted, sess.run(list(wanted), feeds)))

        return Opened(meta, run_outputs, provider, names)
    if path.suffix not in EXPORTED_SUFFIXES:
        raise ValueError(f"{path}: unknown exported-model type {path.suffix!r}")
    import torch

    extra = {"stereorisk.json": ""}
    dev = torch_device(device)
    if path.suffix == ".ts":
        module = torch.jit.load(str(path), map_location=dev, _extra_files=extra)
    else:
        module = torch.export.load(str(path), extra_files=extra).module().to(dev)
    meta = json.loads(extra["stereorisk.json"] or "{}")
    if check:
        check_contract(meta, path)
    dtype = torch.uint8 if meta.get("input_dtype") == "uint8" else torch.float32
    if threads:
        torch.set_num_threads(threads)
    names = tuple(meta.get("outputs", "disparity").split(","))

    def run_torch(left: np.ndarray, right: np.ndarray, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
        with torch.no_grad():  # a traced module computes every output; only the wanted ones are copied
            out = module(torch.as_tensor(np.asarray(left)).to(dev, dtype), torch.as_tensor(np.asarray(right)).to(dev, dtype))
        out = out if isinstance(out, (tuple, list)) else (out,)
        return {n: t.cpu().numpy() for n, t in zip(names, out) if n in wanted}

    return Opened(meta, run_torch, f"torch {dev.type}", names)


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
