"""INT8 post-training static quantization of an ONNX export (``stereorisk export --onnx --int8``).

The cost aggregation's 3-D convolutions (the ONNX nodes under ``coarse`` and ``fine``: reduce,
hourglasses, attention gates; where the time goes) become QDQ pairs: per-channel symmetric int8
weights, per-tensor uint8 activations whose ranges come from calibration on synthetic scenes
(:data:`CALIBRATION_SCENES` at :data:`CALIBRATION_SIZE`, seed :data:`CALIBRATION_SEED`, the 99.9999th
percentile of each activation: min/max ranges let a few outliers spend the 256 levels, tighter
percentiles clip real values). Everything
else stays fp32, as the bf16 path keeps it: the cost-volume sampling (``GridSample``), the softmax,
the risk head's bisection and the hypothesis arithmetic; and two groups of convolutions, chosen by
measurement on the shipped model (OpenVINO, 4 synthetic scenes at 384x1248, pixels moved > 1 px
against fp32 / its time against fp32, docs/int8.md):

- each ``classify`` convolution, the logits the softmax turns into a density (quantized with the
  rest, min/max ranges: 6.8-8.6 % of pixels moved);
- the feature extractor (``features``, 2-D, 0.21 s of fp32's 1.55 s): quantized too, the
  disparity moved 4.5 % and the interval's upper bound 5.8 % (over the gate) for 0.62x the fp32
  time; kept fp32, 3.4 % and 4.6 % for 0.68x (on the first AVX2 EPYC measured; on a Zen 2 EPYC,
  whose AVX2 int8 kernel is only ~1.3x its fp32 one, 0.86x, and every convolution INT8 0.82x).

One QDQ file serves both CPU runtimes (onnxruntime's quantization tool writes it; OpenVINO's ONNX
frontend turns each QDQ pair into a FakeQuantize, which its CPU plugin runs as int8 kernels;
TensorRT's INT8 takes QDQ too), so no NNCF is needed.
"""

from __future__ import annotations

import json
import re
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np
from stereorisk.errors import StereoRiskError

NETWORK_MODULES = ("/features/", "/coarse/", "/fine/")  # the network's layers (ov_backend.NETWORK_MODULES)
FP32_CONVS = re.compile(r"/features/|/classify/")  # convolutions kept fp32 (see the module docstring)
CALIBRATION_SCENES = 16
CALIBRATION_SIZE = (256, 512)  # (height, width) px
CALIBRATION_SEED = 5151  # apart from training (2024), the export gates (4242), eval (2026) and held-out cards (31337)
PERCENTILE = 99.9999  # of each activation's values: 99.99 moved 4.3 % of pixels, 99.999 3.1 %, 99.9999 3.4 % with EPE +0.9 % (docs/int8.md)


def quantized_convs(model) -> tuple[list[str], list[str]]:
    """``(quantized, kept fp32)`` Conv node names of an ONNX ``ModelProto`` by the rule above."""
    convs = [n.name for n in model.graph.node if n.op_type == "Conv" and n.name.startswith(NETWORK_MODULES)]
    return [c for c in convs if not FP32_CONVS.search(c)], [c for c in convs if FP32_CONVS.search(c)]


def quantize_int8(src: str | Path, dst: str | Path, *, scenes: int = CALIBRATION_SCENES,
                  size: tuple[int, int] = CALIBRATION_SIZE, seed: int = CALIBRATION_SEED,
                  progress: Callable[[str], None] | None = None) -> dict:
    """Write ``dst``, the INT8 (QDQ) version of the fp32 ONNX export ``src``, calibrated on
    ``scenes`` synthetic scenes of ``size`` (the model's disparity range); its metadata is ``src``'s
    with ``precision`` = ``int8`` and ``int8_calibration`` (a JSON record of the above). Returns that
    record plus ``quantized`` / ``kept`` (node names)."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static

    from stereorisk.data import SyntheticStereo
    from stereorisk.runtime.inputs import Padding

    src, dst = Path(src), Path(dst)
    model = onnx.load(str(src))
    meta = {p.key: p.value for p in model.metadata_props}
    if meta.get("precision") not in (None, "", "fp32"):
        raise StereoRiskError(f"{src}: an {meta['precision']} export; quantize the fp32 ONNX export")
    quantized, kept = quantized_convs(model)
    if not quantized:
        raise StereoRiskError(f"{src}: no convolution of the network's layers to quantize (not a stereorisk network export?)")
    max_disp = float(meta.get("max_disp") or 192.0)
    h, w = size
    if meta.get("dynamic") == "false" and (meta.get("height"), meta.get("width")) != (str(h), str(w)):
        h, w = int(meta["height"]), int(meta["width"])  # a static export calibrates at its own size

    class Scenes(CalibrationDataReader):
        def __init__(self) -> None:
            self.stream = iter(SyntheticStereo(scenes, seed=seed, height=h, width=w, max_disp=max_disp))
            self.done = 0

        def get_next(self):
            s = next(self.stream, None)
            if s is None:
                return None
            self.done += 1
            if progress:
                progress(f"calibrating INT8: scene {self.done}/{scenes}")
            pad = Padding(*s["left"].shape[:2])
            dtype = np.uint8 if meta.get("input_dtype") == "uint8" else np.float32
            return {k: pad.pad(s[k]).astype(dtype) for k in ("left", "right")}

    record = {"scenes": scenes, "size": [h, w], "seed": seed, "method": f"percentile {PERCENTILE}",
              "weights": "int8 per channel, symmetric", "activations": "uint8 per tensor", "quantized_convs": len(quantized),
              "fp32_convs": kept}
    import logging

    quiet = logging.getLogger().level  # the quantization tool warns on the root logger for every fused bias
    logging.getLogger().setLevel(logging.ERROR)
    with tempfile.TemporaryDirectory(dir=dst.parent) as tmp:
        out = Path(tmp) / "int8.onnx"
        try:
            quantize_static(str(src), str(out), Scenes(), quant_format=QuantFormat.QDQ, op_types_to_quantize=["Conv"],
                            nodes_to_quantize=quantized, per_channel=True, activation_type=QuantType.QUInt8,
                            weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.Percentile,
                            extra_options={"CalibPercentile": PERCENTILE})
        finally:
            logging.getLogger().setLevel(quiet)
        qmodel = onnx.load(str(out))
    del qmodel.metadata_props[:]
    for k, v in {**meta, "precision": "int8", "int8_calibration": json.dumps(record)}.items():
        qmodel.metadata_props.add(key=k, value=v)
    from stereorisk.io import atomic_path

    with atomic_path(dst) as tmp_path:  # the caller decides about an existing file (and the gate)
        onnx.save(qmodel, str(tmp_path))
    return {**record, "quantized": quantized, "kept": kept}
