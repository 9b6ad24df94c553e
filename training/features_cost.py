"""Issue 51, point 3: what each feature variant costs at 384x1248 (KITTI size), in one run; and
issue 56: what each variant of the ``fast`` network costs against the shipped model.

Each checkpoint (or ``PRESET`` / ``PRESET:field=value,...``, the network with random weights:
the weights do not change the time) is exported to ONNX (dynamic, 11 unrolled bisection steps, not verified: this
measures speed only) and timed round-robin on onnxruntime's CPU provider and OpenVINO fp32, so a
slow phase of the shared machine hits every variant alike and the ratios hold; FLOPs are torch's
counter on the eager network. Run it with nothing else on the CPU (pause a training run with
SIGSTOP). Usage, from the repository root::

    python training/features_cost.py runs/ablation-resnet/last.pt runs/ablation-lite0/last.pt runs/ablation-lite0-resnet/last.pt
    python training/features_cost.py stereorisk/models/default.pt fast-filter fast-filter:cost_filter=4,cost_width=8

``REPEATS`` (environment, default 5).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

import torch

from stereorisk.export.benchmark import _interleaved, cpu_id, model_flops
from stereorisk.export.pipeline import ExportOptions, export_model
from stereorisk.nn.checkpoint import model_from_checkpoint
from stereorisk.nn.networks import build_model
from stereorisk.runtime import openvino_available, openvino_model, ort_session

H, W = 384, 1248


def open_variant(spec: str) -> tuple[torch.nn.Module, str]:
    """A checkpoint file (named by its features, issue 51's variants) or ``PRESET[:field=value,...]``
    with random weights (named by the spec)."""
    if Path(spec).is_file():
        model = model_from_checkpoint(spec)[0]
        return model, getattr(model.cfg, "features", None) or Path(spec).stem
    preset, _, fields = spec.partition(":")
    overrides = {k: int(v) for k, v in (f.split("=") for f in fields.split(",") if f)}
    return build_model(preset, **overrides), spec


def main() -> None:
    paths = sys.argv[1:]
    repeats = int(os.environ.get("REPEATS", "5"))
    g = torch.Generator().manual_seed(0)
    left, right = (torch.randint(0, 256, (1, 3, H, W), generator=g).float().numpy() for _ in range(2))
    fns, flops = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for i, path in enumerate(paths):
            model, name = open_variant(path)
            model.configure_head(iters=11)
            model.eval()
            flops[name] = model_flops(model, H, W) / 1e9
            opts = ExportOptions(formats=("onnx",), out=Path(tmp) / f"m{i}", iters=11, height=256, width=512,
                                 dynamic=True, verify=False)
            onnx_path = export_model(model, opts, base=Path(tmp) / f"m{i}").files[0]
            sess = ort_session(onnx_path, "cpu")[0]
            fns[f"{name} onnxruntime"] = lambda s=sess: s.run(["disparity"], {"left": left, "right": right})
            if openvino_available():
                run_ov = openvino_model(onnx_path.read_bytes(), "fp32")[0]
                fns[f"{name} openvino fp32"] = lambda r=run_ov: r(left, right, ("disparity",))
        times = _interleaved(fns, repeats)
    print(json.dumps({"cpu": cpu_id(), "size": f"{H}x{W}", "repeats": repeats, "gflops": flops,
                      "ms": {k: round(1000 * v, 1) for k, v in times.items()}}, indent=1))


if __name__ == "__main__":
    main()
