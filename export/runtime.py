"""Open an exported model file once: its stereorisk metadata and a callable that runs it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
import torch

Runner = Callable[[torch.Tensor, torch.Tensor], np.ndarray]


def open_exported(path: str | Path, *, full_check: bool = False,
                  validate: Callable[[dict[str, str]], None] | None = None) -> tuple[dict[str, str], Runner]:
    """``(metadata, run)`` for an ``.onnx`` (onnxruntime CPU), ``.ts`` or ``.pt2`` file.

    ``run(left, right)`` takes ``[B,3,H,W]`` tensors in 0-255, casts them to the file's input dtype
    and returns float32 disparity ``[B,H,W]`` as numpy. ONNX files pass ``onnx.checker`` before a
    session is created (``full_check`` adds shape inference); ``validate(metadata)``, if given, runs
    before an onnxruntime session is built and may raise to refuse the file.
    """
    path = Path(path)
    if path.suffix == ".onnx":
        import onnx
        import onnxruntime as ort

        proto = onnx.load(str(path), load_external_data=False)
        onnx.checker.check_model(str(path), full_check=full_check)
        meta = {p.key: p.value for p in proto.metadata_props}
        if validate is not None:
            validate(meta)
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        np_dtype = np.uint8 if meta.get("input_dtype") == "uint8" else np.float32

        def run(left: torch.Tensor, right: torch.Tensor) -> np.ndarray:
            feeds = {"left": left.cpu().numpy().astype(np_dtype), "right": right.cpu().numpy().astype(np_dtype)}
            return sess.run(["disparity"], feeds)[0]

        return meta, run
    extra = {"stereorisk.json": ""}
    if path.suffix == ".ts":
        module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    elif path.suffix == ".pt2":
        module = torch.export.load(str(path), extra_files=extra).module()
    else:
        raise ValueError(f"{path}: unknown exported-model type {path.suffix!r}")
    meta = json.loads(extra["stereorisk.json"] or "{}")
    if validate is not None:
        validate(meta)
    dtype = torch.uint8 if meta.get("input_dtype") == "uint8" else torch.float32

    def run_torch(left: torch.Tensor, right: torch.Tensor) -> np.ndarray:
        with torch.no_grad():
            return module(left.to(dtype), right.to(dtype)).cpu().numpy()

    return meta, run_torch
