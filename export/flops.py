"""FLOPs of an exported ONNX graph, per stage, counted from the graph itself (independent of torch's
counter): shape inference (onnxruntime's symbolic one where installed, else onnx's) gives every
tensor's shape in a static export, and each
convolution, transposed convolution, MatMul and Gemm costs two FLOPs per multiply-add. A node's
stage is the first component of its name (the exporter names nodes by module path:
``/aggregation/enc1/...`` -> ``aggregation``). Element-wise ops, softmax and the bisection are not
counted (as in the published FLOP tables: LightStereo, CoEx).

Usage: ``python -m stereorisk.export.flops MODEL.onnx`` (a static export: ``--height H --width W``
without ``--dynamic``) prints the GFLOP of each stage and the total.
"""

from __future__ import annotations

import sys
from math import prod
from pathlib import Path

import onnx
from onnx import shape_inference


def _stage(name: str) -> str:
    parts = [p for p in name.split("/") if p]
    return parts[0] if len(parts) > 1 else "other"


def onnx_flops(model: str | Path | onnx.ModelProto) -> dict[str, float]:
    """``{stage: FLOPs}`` of one forward pass of a static ONNX export; a ``ValueError`` naming a
    node whose shapes shape inference could not give (a dynamic export)."""
    proto = onnx.load(str(model)) if not isinstance(model, onnx.ModelProto) else model
    try:  # onnxruntime's symbolic inference follows shapes that Shape/Expand ops compute; onnx's stops there
        from onnxruntime.tools.symbolic_shape_infer import SymbolicShapeInference

        g = SymbolicShapeInference.infer_shapes(proto, auto_merge=True).graph
    except ImportError:
        g = shape_inference.infer_shapes(proto, data_prop=True).graph
    shapes = {v.name: [d.dim_value if d.HasField("dim_value") else None for d in v.type.tensor_type.shape.dim]
              for v in (*g.value_info, *g.input, *g.output)}
    shapes.update({t.name: list(t.dims) for t in g.initializer})
    out: dict[str, float] = {}

    def shape(name: str, node) -> list[int]:
        s = shapes.get(name)
        if s is None or any(d is None or d <= 0 for d in s):
            raise ValueError(f"{node.name or node.op_type}: no static shape for {name!r}; count a static export")
        return s

    for node in g.node:
        if node.op_type == "Conv":
            w = shape(node.input[1], node)  # [Cout, Cin/g, kh, kw]
            flops = 2 * prod(shape(node.output[0], node)) * prod(w[1:])
        elif node.op_type == "ConvTranspose":
            w = shape(node.input[1], node)  # [Cin, Cout/g, kh, kw]
            flops = 2 * prod(shape(node.input[0], node)) * prod(w[1:])
        elif node.op_type in ("MatMul", "Gemm"):
            a = shape(node.input[0], node)
            k = a[-2] if node.op_type == "Gemm" and any(x.name == "transA" and x.i for x in node.attribute) else a[-1]
            flops = 2 * prod(shape(node.output[0], node)) * k
        else:
            continue
        stage = _stage(node.name)
        out[stage] = out.get(stage, 0.0) + float(flops)
    return out


def main(path: str) -> None:
    stages = onnx_flops(path)
    for stage, flops in sorted(stages.items(), key=lambda kv: -kv[1]):
        print(f"{stage:16s} {flops / 1e9:8.2f} GFLOP")
    print(f"{'total':16s} {sum(stages.values()) / 1e9:8.2f} GFLOP")


if __name__ == "__main__":
    main(sys.argv[1])
