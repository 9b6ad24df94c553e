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


class Predictor:
    """Wraps a network: ``predictor(left, right)`` with uint8 RGB ``[H,W,3]`` arrays of equal size
    returns float32 disparity ``[H,W]`` in pixels of the input resolution.

    ``info`` describes the model (path, preset config, head, iterations) for reports.
    """

    def __init__(self, model: StereoRisk, *, device: str = "cpu", info: dict[str, Any] | None = None) -> None:
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.info = {"head": model.cfg.head, "iters": model.cfg.iters, "max_disp": model.cfg.max_disp, **(info or {})}

    @classmethod
    def from_path(cls, path: str | Path, *, device: str = "cpu", head: str | None = None,
                  iters: int | None = None) -> "Predictor":
        """Load a model file: a ``.pt`` checkpoint written by ``stereorisk train``."""
        path = Path(path)
        if path.suffix != ".pt":
            raise ValueError(f"{path}: unsupported model file type {path.suffix!r}; pass a .pt checkpoint")
        model, ckpt = model_from_checkpoint(path)
        changes = {k: v for k, v in (("head", head), ("iters", iters)) if v is not None}
        if changes:
            model.configure_head(**changes)
        recipe = ckpt.get("recipe", {})
        return cls(model, device=device, info={"model": str(path), "format": "checkpoint",
                                               "preset": recipe.get("preset"), "recipe": recipe.get("name"),
                                               "step": ckpt.get("step")})

    @torch.no_grad()
    def __call__(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        if left.shape != right.shape:
            raise ValueError(f"left image {left.shape[1]}x{left.shape[0]} and right image "
                             f"{right.shape[1]}x{right.shape[0]} differ in size; pass a rectified pair of equal size")
        to_t = lambda a: torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))[None].to(self.device)  # noqa: E731
        lt, rt = to_t(left), to_t(right)
        padder = InputPadder(*lt.shape[-2:])
        return padder.unpad(self.model(*padder.pad(lt, rt)))[0].cpu().numpy().astype(np.float32)
