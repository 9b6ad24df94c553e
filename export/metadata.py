"""What an exported model carries: its contract metadata (written through
:func:`stereorisk.runtime.contract_metadata`, the one place that also reads and checks it), derived
from the network itself, and the graph checks every export must pass."""

from __future__ import annotations

from typing import Any

import torch

import stereorisk
from stereorisk.errors import StereoRiskError
from stereorisk.nn.model import StereoRisk
from stereorisk.runtime import FORMAT, FORMAT_VERSION, contract_metadata

__all__ = ["FORBIDDEN_OPS", "FORMAT", "FORMAT_VERSION", "FP32_OPS", "forbidden_nodes", "float64_tensors", "fp16_violations",
           "model_metadata", "output_names", "precision_of"]

FORBIDDEN_OPS = ("Loop", "If", "Scan")  # the bisection must be unrolled into static ops


def output_names(model: StereoRisk) -> list[str]:
    """Names of the exported graph's outputs: ``disparity``, then ``risk`` when ``model.return_risk``,
    then ``lower`` and ``upper`` when ``model.interval`` is set."""
    return model.output_names()


def precision_of(model: StereoRisk) -> str:
    """``fp16`` for a :func:`~stereorisk.export.half_model` copy, else ``fp32``."""
    return "fp16" if next(model.parameters()).dtype == torch.float16 else "fp32"


def model_metadata(model: StereoRisk, *, input_dtype: str, dynamic: bool, size: tuple[int, int] | None = None,
                   recipe: dict[str, Any] | None = None, step: int | None = None,
                   risk_scale: float = 1.0, interval_scale: tuple[float, float] | None = None,
                   risk_table: tuple | None = None, interval_levels: tuple | None = None) -> dict[str, str]:
    """The contract of an export of ``model`` (ONNX ``metadata_props`` / TorchScript and pt2 extra
    files): head, iterations and precision come from the model, which must run a fixed-step head."""
    cfg = model.cfg
    if cfg.iters is None and cfg.solver == "bisect" and cfg.head != "expectation":
        raise StereoRiskError("an exported model needs a fixed-step head: model.configure_head(iters=K) first")
    recipe = recipe or {}
    return contract_metadata(
        config=cfg.to_dict(), head=cfg.head, solver=cfg.solver, kernel=cfg.kernel, sigma=cfg.sigma,
        max_disp=cfg.max_disp, iters=cfg.iters or 0, precision=precision_of(model), outputs=tuple(output_names(model)),
        input_dtype=input_dtype, dynamic=dynamic, size=size, package_version=stereorisk.__version__,
        preset=str(recipe.get("preset", "")), recipe=str(recipe.get("name", "")), step=step, risk_scale=risk_scale,
        arch=getattr(cfg, "arch", "stereorisk"), interval=model.interval,
        interval_scale=interval_scale if model.interval is not None else None, risk_table=risk_table,
        interval_levels=interval_levels if model.interval is not None and interval_scale is not None else None)


# Op types whose inputs must be fp32 even in an fp16 export (why: stereorisk.nn.model.FP32_PARTS; the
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


def float64_tensors(proto) -> list[str]:
    """Names of float64 values in an ONNX model: initializers, constants, casts and inferred tensors.

    An export must have none: TensorRT and several other execution providers have no float64 ops,
    and GPUs run them at a fraction of fp32 speed (the risk head's sums are fp32-stable by design).
    """
    import onnx

    double = onnx.TensorProto.DOUBLE
    g = onnx.shape_inference.infer_shapes(proto).graph
    found = [f"initializer {t.name}" for t in g.initializer if t.data_type == double]
    for n in g.node:
        for att in n.attribute:
            if (att.type == onnx.AttributeProto.TENSOR and att.t.data_type == double) or (
                    n.op_type == "Cast" and att.name == "to" and att.i == double):
                found.append(f"{n.op_type} {n.name}")
    found += [f"tensor {v.name}" for v in list(g.value_info) + list(g.input) + list(g.output)
              if v.type.tensor_type.elem_type == double]
    return found
