"""ONNX, TorchScript and torch.export writers for a Stereo Risk network with a fixed-step bisection.

Each writer takes an eval-mode network whose head runs exactly ``iters`` bisection steps (the
``torch.where`` form of :func:`stereorisk.l1_risk`), so tracing unrolls the loop into static ops.
Files are written to a temporary name and renamed once complete.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import warnings
from pathlib import Path

import torch

from stereorisk.errors import StereoRiskError
from stereorisk.io import atomic_path
from stereorisk.nn.model import StereoRisk

from .metadata import float64_tensors, forbidden_nodes, fp16_violations, output_names


class ExportError(StereoRiskError, RuntimeError):
    """An export that failed or produced a graph that breaks the contract."""


def example_inputs(height: int, width: int, dtype: str = "float32", batch: int = 1, seed: int = 0):
    """Random 0-255 RGB pairs ``[B,3,H,W]``: uniform noise is the hardest case for bisection parity."""
    g = torch.Generator().manual_seed(seed)
    pair = [torch.randint(0, 256, (batch, 3, height, width), generator=g) for _ in range(2)]
    return tuple(p.to(torch.uint8 if dtype == "uint8" else torch.float32) for p in pair)


@contextlib.contextmanager
def _quiet():
    """Exporters print progress and tracer warnings; the CLI reports its own summary instead."""
    # no_grad: with gradients enabled the risk head runs as an autograd.Function, which tracers
    # cannot see into; without, it is plain tensor ops that they unroll.
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), torch.no_grad():
        # torch.jit.trace is deprecated in recent torch (FutureWarning) but remains the one way to
        # get a TorchScript graph of this model (scripting cannot handle parts of it): silenced on purpose.
        warnings.simplefilter("ignore")
        yield


def dynamic_shapes() -> dict:
    """torch.export dims: any batch, H and W any multiple of 32 from 64 to 4096."""
    b = torch.export.Dim("batch", min=1, max=64)
    h = torch.export.Dim("h32", min=2, max=128)
    w = torch.export.Dim("w32", min=2, max=128)
    spec = {0: b, 2: 32 * h, 3: 32 * w}
    return {"left": spec, "right": spec}


def half_model(model: StereoRisk) -> StereoRisk:
    """An fp16 copy for ``--fp16``: convolutions and activations in fp16, inputs and output stay
    fp32/uint8; the model keeps sampling, softmax and the risk head in fp32 (``FP32_PARTS``)."""
    return copy.deepcopy(model).half().eval()


def export_onnx(model: StereoRisk, path: Path, *, height: int, width: int, dynamic: bool, opset: int,
                exporter: str, input_dtype: str, metadata: dict[str, str], exclusive: bool = False) -> Path:
    """Write ``path`` (.onnx) and check it has no Loop/If/Scan nodes; returns ``path``.

    An fp16 ``model`` (:func:`half_model`) is also checked to keep ``FP32_OPS`` in fp32.
    ``exclusive`` (every exporter): a file created at ``path`` meanwhile is a ``FileExistsError``.
    """
    import onnx

    inputs = example_inputs(height, width, input_dtype)
    outputs = output_names(model)
    with atomic_path(path, exclusive=exclusive) as tmp, _quiet():
        if exporter == "legacy":
            axes = ({"left": {0: "batch", 2: "height", 3: "width"}, "right": {0: "batch", 2: "height", 3: "width"}}
                    | {name: {0: "batch", 1: "height", 2: "width"} for name in outputs}) if dynamic else None
            torch.onnx.export(model, inputs, str(tmp), input_names=["left", "right"], output_names=outputs,
                              opset_version=opset, dynamic_axes=axes, dynamo=False, do_constant_folding=True)
        else:
            shapes = dynamic_shapes() if dynamic else None
            prog = torch.onnx.export(model, inputs, input_names=["left", "right"], output_names=outputs,
                                     opset_version=opset, dynamo=True, dynamic_shapes=shapes, optimize=True)
            prog.save(str(tmp))
        proto = onnx.load(str(tmp))
        bad = forbidden_nodes(proto.graph)
        if bad:
            raise ExportError(f"the ONNX graph contains {', '.join(sorted(set(bad)))} nodes; the bisection must be unrolled")
        doubles = float64_tensors(proto)
        if doubles:
            raise ExportError(f"the ONNX graph computes in float64 ({', '.join(doubles[:3])}); exports must be "
                              "fp32 so that every runtime runs them")
        if next(model.parameters()).dtype == torch.float16:
            wrong = fp16_violations(proto)
            if wrong:
                raise ExportError(f"fp16 export computes {', '.join(wrong)} in fp16; these must stay fp32")
        if dynamic:
            dims = [d for i in proto.graph.input for d in i.type.tensor_type.shape.dim]
            if not all(d.dim_param for k, d in enumerate(dims) if k % 4 in (0, 2, 3)):
                raise ExportError("the exporter froze a dimension meant to be dynamic; try `exporter` legacy")
        del proto.metadata_props[:]
        for k, v in metadata.items():
            proto.metadata_props.add(key=k, value=v)
        onnx.save(proto, str(tmp))
    return path


def export_torchscript(model: StereoRisk, path: Path, *, height: int, width: int, input_dtype: str,
                       metadata: dict[str, str], exclusive: bool = False) -> Path:
    """Trace to TorchScript (``.ts``) with the metadata as the extra file ``stereorisk.json``."""
    inputs = example_inputs(height, width, input_dtype)
    with atomic_path(path, exclusive=exclusive) as tmp, _quiet():
        traced = torch.jit.trace(model, inputs, check_trace=False)
        torch.jit.save(traced, str(tmp), _extra_files={"stereorisk.json": json.dumps(metadata)})
    return path


def export_pt2(model: StereoRisk, path: Path, *, height: int, width: int, input_dtype: str, dynamic: bool,
               metadata: dict[str, str], exclusive: bool = False) -> Path:
    """Write a ``torch.export`` program (``.pt2``) with the metadata as the extra file ``stereorisk.json``."""
    inputs = example_inputs(height, width, input_dtype)
    with atomic_path(path, exclusive=exclusive) as tmp, _quiet():
        program = torch.export.export(model, inputs, dynamic_shapes=dynamic_shapes() if dynamic else None, strict=False)
        torch.export.save(program, str(tmp), extra_files={"stereorisk.json": json.dumps(metadata)})
    return path
