"""The contract an exported model carries: what the runtime needs to know to feed it correctly."""

from __future__ import annotations

import json
from typing import Any

import stereorisk
from stereorisk.model import PAD_MULTIPLE, StereoRisk

FORMAT = "stereorisk-model"
FORMAT_VERSION = 1
FORBIDDEN_OPS = ("Loop", "If", "Scan")  # the bisection must be unrolled into static ops


def model_metadata(model: StereoRisk, *, iters: int, input_dtype: str, dynamic: bool,
                   size: tuple[int, int] | None = None, recipe: dict[str, Any] | None = None,
                   step: int | None = None) -> dict[str, str]:
    """String key/values for ONNX ``metadata_props`` / TorchScript extra files / pt2 extra files."""
    cfg = model.cfg
    recipe = recipe or {}
    meta = {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "package_version": stereorisk.__version__,
        "preset": str(recipe.get("preset", "")),
        "config": json.dumps(cfg.to_dict(), sort_keys=True),
        "max_disp": str(cfg.max_disp),
        "pad_multiple": str(PAD_MULTIPLE),
        "iters": str(iters),
        "sigma": str(cfg.sigma),
        "head": cfg.head,
        "kernel": cfg.kernel,
        "input_layout": "NCHW RGB 0-255",
        "input_dtype": input_dtype,
        "inputs": "left,right",
        "outputs": "disparity",
        "dynamic": str(dynamic).lower(),
        # A static export runs at exactly this padded size (empty when dynamic).
        "height": "" if dynamic or size is None else str(size[0]),
        "width": "" if dynamic or size is None else str(size[1]),
        "recipe": str(recipe.get("name", "")),
        "step": "" if step is None else str(step),
    }
    return meta


def forbidden_nodes(graph) -> list[str]:
    """Op types from :data:`FORBIDDEN_OPS` anywhere in an ONNX graph (subgraphs included)."""
    found = []
    for node in graph.node:
        if node.op_type in FORBIDDEN_OPS:
            found.append(node.op_type)
        for attr in node.attribute:
            if attr.g is not None and len(attr.g.node):
                found += forbidden_nodes(attr.g)
            for g in attr.graphs:
                found += forbidden_nodes(g)
    return found
