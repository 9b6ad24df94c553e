"""The contract an exported model carries: what the runtime needs to know to feed it correctly."""

from __future__ import annotations

import json
from typing import Any

import stereorisk
from stereorisk.model import PAD_MULTIPLE, StereoRisk

FORMAT = "stereorisk-model"
FORMAT_VERSION = 1
FORBIDDEN_OPS = ("Loop", "If", "Scan")  # the bisection must be unrolled into static ops


def output_names(model: StereoRisk) -> list[str]:
    """Names of the exported graph's outputs: ``disparity``, then ``risk`` when ``model.return_risk``."""
    return ["disparity", "risk"] if model.return_risk else ["disparity"]


def model_metadata(model: StereoRisk, *, iters: int, input_dtype: str, dynamic: bool,
                   size: tuple[int, int] | None = None, recipe: dict[str, Any] | None = None,
                   step: int | None = None, precision: str = "fp32") -> dict[str, str]:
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
        "solver": cfg.solver,
        "kernel": cfg.kernel,
        "input_layout": "NCHW RGB 0-255",
        "input_dtype": input_dtype,
        "precision": precision,  # fp16: convolutions in fp16, FP32_OPS and the risk head in fp32
        "inputs": "left,right",
        "outputs": ",".join(output_names(model)),
        "dynamic": str(dynamic).lower(),
        # A static export runs at exactly this padded size (empty when dynamic).
        "height": "" if dynamic or size is None else str(size[0]),
        "width": "" if dynamic or size is None else str(size[1]),
        "recipe": str(recipe.get("name", "")),
        "step": "" if step is None else str(step),
    }
    return meta


# Op types whose inputs must be fp32 even in an fp16 export (why: stereorisk.model.FP32_PARTS; the
# risk head's Where/Min/Max steps follow from the fp32 Softmax feeding them).
FP32_OPS = ("GridSample", "Softmax")


def fp16_violations(proto) -> list[str]:
    """Names of :data:`FP32_OPS` nodes of an ONNX model whose first input is not fp32 (shape inference)."""
    import onnx

    inferred = onnx.shape_inference.infer_shapes(proto)
    g = inferred.graph
    types = {v.name: v.type.tensor_type.elem_type for v in list(g.value_info) + list(g.input) + list(g.output)}
    return [f"{n.op_type} {n.name}" for n in g.node
            if n.op_type in FP32_OPS and types.get(n.input[0]) != onnx.TensorProto.FLOAT]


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
