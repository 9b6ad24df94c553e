"""Issue 56's speed bar on the files that ship: each ONNX model (``LABEL=PATH``) timed on onnxruntime's
CPU provider and OpenVINO fp32 at 384x1248 (KITTI) and 480x640 (VGA), every output fetched (disparity,
risk, the 90 % interval), round-robin in one run so that a slow phase of the shared machine hits every
file alike and the ratios hold. ``stereorisk benchmark`` measures presets with random weights; the
shipped default model is not the bare ``small`` preset (its range opening, its features), so the bar
("at most 0.2x the shipped model's time") is read here. Run it with nothing else on the CPU (pause a
training run with SIGSTOP). Usage, from the repository root::

    python docs/shipped_speed.py default=stereorisk/models/default.onnx fast=stereorisk/models/fast.onnx

``REPEATS`` (environment, default 5). Prints JSON: the CPU, the files by label, each median in ms and each file's ratio
to the first file's on the same runtime and size; ``training/model_card.py --speed`` puts it into
a card, whose pages quote it (``docs/card_figures.py``).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from stereorisk.export.benchmark import _interleaved, cpu_id, cpuinfo
from stereorisk.runtime import openvino_available, openvino_model, ort_session

SIZES = {"kitti": (384, 1248), "vga": (480, 640)}


def main() -> None:
    specs = [a.split("=", 1) for a in sys.argv[1:]]
    if not specs or any(len(s) != 2 or not Path(s[1]).is_file() for s in specs):
        raise SystemExit("usage: python docs/shipped_speed.py LABEL=MODEL.onnx [LABEL=MODEL.onnx ...]")
    repeats = int(os.environ.get("REPEATS", "5"))
    rng = np.random.default_rng(0)
    pairs = {k: [rng.integers(0, 256, (1, 3, h, w)).astype(np.float32) for _ in range(2)] for k, (h, w) in SIZES.items()}
    fns = {}
    for label, path in specs:
        session = ort_session(Path(path), "cpu")[0]
        run_ov, _, names = openvino_model(Path(path).read_bytes(), "fp32") if openvino_available() else (None, None, ())
        for size, (left, right) in pairs.items():
            fns[(label, "onnxruntime", size)] = lambda s=session, a=left, b=right: s.run(None, {"left": a, "right": b})
            if run_ov is not None:
                fns[(label, "openvino fp32", size)] = lambda r=run_ov, n=names, a=left, b=right: r(a, b, n)
    ms = {k: 1000 * v for k, v in _interleaved(fns, repeats).items()}
    first = specs[0][0]
    rows = [{"model": m, "runtime": rt, "size": f"{s} {SIZES[s][0]}x{SIZES[s][1]}", "ms": round(v, 1),
             f"vs {first}": round(v / ms[(first, rt, s)], 3)} for (m, rt, s), v in ms.items()]
    cpu, cores = cpuinfo()
    print(json.dumps({"command": "python docs/shipped_speed.py " + " ".join(sys.argv[1:]), "files": dict(specs),
                      "cpu": cpu_id(cpu), "cpu_name": cpu.get("model name", "CPU"), "cores": cores or os.cpu_count(),
                      "date": time.strftime("%Y-%m-%d"), "repeats": repeats, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
