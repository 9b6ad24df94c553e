"""One prediction interface shared by eval (and, later, infer and submit): an RGB pair in, a
disparity map out, padded to the model's multiple of 32 and cropped back — never resized."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checkpoint import model_from_checkpoint
from .model import StereoRisk
from .padding import InputPadder
from .sgbm import NAME as SGBM_NAME, SGBM

from stereorisk.export.runtime import DeviceError, torch_device  # device rules shared with exported models


MODEL_SUFFIXES = (".pt", ".onnx", ".ts", ".pt2")
# The model that ships inside the package (issue 7's recipe ``default-model``), used when no model
# is given on the command line.
DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "default.onnx"
MIN_SIZE = 16  # px per side: smaller images carry too few pixels to match (they would be mostly padding)


class ContractError(ValueError):
    """An exported file whose metadata contract this version does not understand."""


class Predictor:
    """Wraps a network: ``predictor(left, right)`` with uint8 RGB ``[H,W,3]`` arrays of equal size
    returns float32 disparity ``[H,W]`` in pixels of the input resolution; ``predictor.predict``
    returns ``(disparity, risk)``, ``risk`` ``[H,W]`` (px) only when built with ``risk=True``.

    ``net`` maps padded float tensors ``[1,3,H,W]`` (0-255) to ``[1,H,W]`` (or, with ``risk``, to a
    ``(disparity, risk)`` pair); ``info`` describes the model (path, format, preset, head,
    iterations) for reports.
    """

    def __init__(self, net, *, device: str | torch.device = "cpu", info: dict[str, Any] | None = None,
                 risk: bool = False) -> None:
        self.device = torch.device(device)
        self.risk = risk
        if isinstance(net, StereoRisk):
            net = net.to(self.device).eval()
            net.return_risk = risk
            info = {"head": net.cfg.head, "iters": net.cfg.iters, "solver": net.cfg.solver, "max_disp": net.cfg.max_disp,
                    "provider": f"torch {self.device.type}", **(info or {})}
        self.net = net
        self.info = info or {}

    @classmethod
    def from_path(cls, path: str | Path, *, device: str = "cpu", threads: int | None = None,
                  head: str | None = None, iters: int | None = None, solver: str | None = None,
                  risk: bool = False) -> "Predictor":
        """Load a model file: a ``.pt`` checkpoint from ``stereorisk train``, or an exported
        ``.onnx`` (onnxruntime), ``.ts`` (TorchScript) or ``.pt2`` (torch.export) from ``stereorisk export``;
        the word ``sgbm`` gives OpenCV's StereoSGBM baseline (:class:`~stereorisk.sgbm.SGBM`, same interface).

        ``device``: ``auto`` (CUDA when available), ``cpu`` or ``cuda`` (a :class:`DeviceError` when
        CUDA cannot be had); ``threads``: intra-op threads (default: the runtime's choice).
        ``info["provider"]`` says what the model runs on. ``risk``: also return the minimum-risk map
        (a checkpoint always can; an exported model needs the output from ``export --risk``).
        """
        if str(path).lower() == SGBM_NAME:  # the classical baseline, not a file
            if head is not None or iters is not None or solver is not None or risk:
                raise ValueError("--model sgbm is OpenCV's StereoSGBM: it has no --head/--iters/--solver and no risk map")
            return SGBM(threads=threads)
        path = Path(path)
        if path.suffix not in MODEL_SUFFIXES:
            raise ValueError(f"{path}: unsupported model file type {path.suffix!r}; pass one of {', '.join(MODEL_SUFFIXES)}")
        if not path.is_file():
            raise ValueError(f"{path}: no such model file")
        if path.suffix != ".pt":
            if head is not None or iters is not None or solver is not None:
                raise ValueError("--head/--iters/--solver apply to .pt checkpoints; an exported model has them built in")
            net, info = _load_exported(path, device, threads, risk)
            return cls(net, info=info, risk=risk)
        dev = torch_device(device)
        if threads:
            torch.set_num_threads(threads)
        model, ckpt = model_from_checkpoint(path)
        changes = {k: v for k, v in (("head", head), ("iters", iters), ("solver", solver)) if v is not None}
        if changes:
            model.configure_head(**changes)
        recipe = ckpt.get("recipe", {})
        return cls(model, device=dev, risk=risk, info={"model": str(path), "format": "checkpoint",
                                                         "preset": recipe.get("preset"), "recipe": recipe.get("name"),
                                                         "step": ckpt.get("step")})

    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return self.predict(left, right)[0]

    @torch.no_grad()
    def predict(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``(disparity, risk)``, both float32 ``[H,W]`` px at the input resolution; ``risk`` is None
        unless this predictor was built with ``risk=True``."""
        if left.shape != right.shape:
            raise ValueError(f"left image {left.shape[1]}x{left.shape[0]} and right image "
                             f"{right.shape[1]}x{right.shape[0]} differ in size; pass a rectified pair of equal size")
        if min(left.shape[:2]) < MIN_SIZE:
            raise ValueError(f"image {left.shape[1]}x{left.shape[0]} is smaller than the minimum "
                             f"{MIN_SIZE}x{MIN_SIZE}; pass a larger rectified pair")
        to_t = lambda a: torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))[None].to(self.device)  # noqa: E731
        lt, rt = to_t(left), to_t(right)
        padder = InputPadder(*lt.shape[-2:])
        padded = padder.pad(lt, rt)
        fixed = self.info.get("size")
        if fixed and tuple(padded[0].shape[-2:]) != tuple(fixed):
            raise ValueError(f"{self.info.get('model')} was exported for {fixed[0]}x{fixed[1]} inputs only, got a "
                             f"{lt.shape[-2]}x{lt.shape[-1]} pair (padded {padded[0].shape[-2]}x{padded[0].shape[-1]}); "
                             "export with --dynamic or at this size")
        out = self.net(*padded)
        maps = [padder.unpad(torch.as_tensor(t))[0].cpu().numpy().astype(np.float32)
                for t in (out if isinstance(out, tuple) else (out,))]
        return maps[0], (maps[1] if self.risk else None)


def default_model() -> Path:
    """The shipped model's path; a ``ValueError`` saying so when this install has none."""
    if not DEFAULT_MODEL.is_file():
        raise ValueError(f"no default model is installed with this stereorisk ({DEFAULT_MODEL} is missing); "
                         "pass --model FILE (a .pt checkpoint or an exported .onnx/.ts/.pt2)")
    return DEFAULT_MODEL


def _load_exported(path: Path, device: str, threads: int | None, risk: bool = False):
    """``(net, info)`` for an exported model, after checking its metadata contract."""
    from stereorisk.export import FORMAT, FORMAT_VERSION
    from stereorisk.export.runtime import open_exported

    def check_contract(meta: dict[str, str]) -> None:
        if meta.get("format") != FORMAT:
            raise ContractError(f"{path}: not a stereorisk export (no '{FORMAT}' metadata); export it with 'stereorisk export'")
        if int(meta.get("format_version", "0")) > FORMAT_VERSION or meta.get("input_layout") != "NCHW RGB 0-255":
            raise ContractError(f"{path}: model contract version {meta.get('format_version')} is not one this "
                                "stereorisk understands; upgrade stereorisk or re-export the model")

    try:
        opened = open_exported(path, validate=check_contract, device=device, threads=threads)
    except (ContractError, DeviceError):
        raise
    except Exception as exc:  # noqa: BLE001 - any decoding failure means an unusable file
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{path}: not a readable exported model ({first})") from None
    meta = opened.meta
    if risk and "risk" not in opened.outputs:
        raise ValueError(f"{path} has no risk output; re-export it with 'stereorisk export --risk' or pass the .pt checkpoint")
    info = {"model": str(path), "format": path.suffix.lstrip("."), "preset": meta.get("preset"), "provider": opened.provider,
            "head": meta.get("head"), "iters": int(meta["iters"]), "solver": meta.get("solver", "bisect"), "recipe": meta.get("recipe"),
            "step": meta.get("step"), "size": (int(meta["height"]), int(meta["width"])) if meta.get("height") else None}
    if risk:
        return (lambda left, right: tuple(opened.run_all(left, right)[k] for k in ("disparity", "risk"))), info
    return opened.run, info
