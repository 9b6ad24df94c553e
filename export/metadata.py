"""What an exported model carries: its contract metadata (written through
:class:`stereorisk.runtime.contract.ModelContract`, the one place that also reads and checks it), derived
from the network itself, and the graph checks every export must pass."""

from __future__ import annotations

from typing import Any

import torch

import stereorisk
from stereorisk.errors import StereoRiskError
from stereorisk.nn.model import StereoRisk
from stereorisk.runtime import FORMAT, FORMAT_VERSION
from stereorisk.runtime.contract import Calibration, ModelContract

__all__ = ["FORBIDDEN_OPS", "FORMAT", "FORMAT_VERSION", "FP32_OPS", "forbidden_nodes", "float64_tensors", "fp16_violations",
           "model_contract", "model_metadata", "output_names", "precision_of"]

FORBIDDEN_OPS = ("Loop", "If", "Scan")  # the bisection must be unrolled into static ops


def output_names(model: StereoRisk) -> list[str]:
    """Names of the exported graph's outputs: ``disparity``, then ``risk`` when ``model.return_risk``,
    then ``lower`` and ``upper`` when ``model.interval`` is set."""
    return model.output_names()


def precision_of(model: StereoRisk) -> str:
    """``fp16`` for a :func:`~stereorisk.export.half_model` copy, else ``fp32``."""
    return "fp16" if next(model.parameters()).dtype == torch.float16 else "fp32"


def model_contract(model: StereoRisk, *, input_dtype: str, dynamic: bool, size: tuple[int, int] | None = None,
                   recipe: dict[str, Any] | None = None, step: int | None = None,
                   calibration: Calibration | None = None) -> ModelContract:
    """The contract of an export of ``model``: head, iterations, outputs and precision come from the
    model, which must run a fixed-step head; of ``calibration``, the risk table goes with a risk
    output and the interval's widths and levels with interval outputs."""
    cfg = model.cfg
    if cfg.iters is None and cfg.solver == "bisect" and cfg.head != "expectation":
        raise StereoRiskError("an exported model needs a fixed-step head: model.configure_head(iters=K) first")
    recipe, cal = recipe or {}, calibration or Calibration()
    outputs = tuple(output_names(model))
    interval_scale = cal.interval_scale if model.interval is not None else None
    cal = Calibration(risk_scale=cal.risk_scale, risk_table=cal.risk_table if "risk" in outputs else None,
                      interval=model.interval, interval_scale=interval_scale,
                      interval_levels=cal.interval_levels if interval_scale is not None else None)
    return ModelContract(
        config=cfg.to_dict(), head=cfg.head, solver=cfg.solver, kernel=cfg.kernel, sigma=cfg.sigma,
        max_disp=cfg.max_disp, iters=cfg.iters or 0, precision=precision_of(model), outputs=outputs,
        input_dtype=input_dtype, dynamic=dynamic, size=size, package_version=stereorisk.__version__,
        preset=str(recipe.get("preset", "")), recipe=str(recipe.get("name", "")), step=step,
        arch=getattr(cfg, "arch", "stereorisk"), calibration=cal)


def model_metadata(model: StereoRisk, **kwargs: Any) -> dict[str, str]:
    """:func:`model_contract` as the string key/values an export carries (ONNX ``metadata_props`` /
    TorchScript and pt2 extra files)."""
    return model_contract(model, **kwargs).to_metadata()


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
