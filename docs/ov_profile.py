"""Where an ONNX export's time goes on OpenVINO's CPU plugin (docs/int8.md): per network module and
per kernel, from OpenVINO's own per-node counters (``PERF_COUNT``), one run after a warm-up.

Usage, from the repository root (compare an fp32 export and its INT8 version on the same machine,
nothing else running)::

    stereorisk export --onnx --dynamic --int8 --force --checkpoint stereorisk/models/default.pt --out /tmp/m
    python docs/ov_profile.py /tmp/m.onnx /tmp/m.int8.onnx --size 384x1248

(``--force`` keeps the INT8 file where it fails its accuracy gate: the shipped model's does, and a
profile measures time, not accuracy.)

Prints, per file, the total of the counters, the modules (``features``, ``coarse/reduce``,
``coarse/hourglasses``, ..., ``other``: sampling, softmax, risk head, reorders), the kernels
(``Convolution brgconv_avx2_f32``, ``Convolution jit_avx2_I8``, ...) and the slowest nodes. The
counters' total is a little below the wall time (it leaves out the gaps between nodes).
"""

from __future__ import annotations

import argparse
import collections

import numpy as np


def module_of(node: str) -> str:
    """``coarse/reduce`` for ``/coarse/reduce/reduce.0/conv/Conv``, ``features`` for a feature node,
    ``cost_filter`` for the fast network's ``/cost_filter/blocks.0/...``, ``other`` for what lies
    outside the network's modules (a graph-level node such as ``/MatMul_4``, or a reorder that
    OpenVINO names after the graph-level node it follows, ``/Div_abcd_acdb_/features/...``: module
    names are lower case, ONNX operators' are not)."""
    parts = node.split("/")
    if len(parts) < 3 or not parts[1][:1].islower():
        return "other"
    return f"{parts[1]}/{parts[2]}" if parts[1] in ("coarse", "fine") else parts[1]


def profile(path: str, height: int, width: int, threads: int | None = None) -> list[tuple[str, str, str, float]]:
    """OpenVINO's counters for one run of ``path`` at ``height`` x ``width`` (px), compiled as the
    runtime compiles it (static size, f32 hint): ``(node, node type, kernel, ms)`` per executed node."""
    import openvino as ov

    core = ov.Core()
    model = core.read_model(path)
    model.reshape({"left": [1, 3, height, width], "right": [1, 3, height, width]})  # as StaticFP32 compiles it
    config = {"PERF_COUNT": True, "INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY"}
    if threads:
        config["INFERENCE_NUM_THREADS"] = threads
    request = core.compile_model(model, "CPU", config).create_infer_request()
    rng = np.random.default_rng(0)  # 0-255 pixels, as a camera gives them (the network normalises inside)
    inputs = {k: rng.integers(0, 256, (1, 3, height, width)).astype(np.float32) for k in ("left", "right")}
    request.infer(inputs)  # warm-up: first-run allocations
    request.infer(inputs)
    return [(p.node_name, p.node_type, p.exec_type, p.real_time.total_seconds() * 1000.0) for p in request.profiling_info]


def report(path: str, rows: list[tuple[str, str, str, float]], height: int, width: int, top: int = 10) -> None:
    """Print :func:`profile`'s rows by module, by kernel and the ``top`` slowest nodes."""
    modules, kernels = collections.Counter(), collections.Counter()
    for node, kind, kernel, ms in rows:
        modules[module_of(node)] += ms
        kernels[f"{kind} {kernel}"] += ms
    print(f"{path}: {sum(modules.values()):.0f} ms in OpenVINO's counters at {height}x{width}")
    for title, table in (("module", modules), ("kernel", kernels)):
        for name, ms in table.most_common(12):
            print(f"  {title:7s} {ms:8.1f} ms  {name}")
    for node, _, kernel, ms in sorted(rows, key=lambda r: -r[3])[:top]:
        print(f"  node    {ms:8.1f} ms  {node} ({kernel})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", help="ONNX exports (fp32 or INT8)")
    ap.add_argument("--size", default="384x1248", help="HxW, pixels")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--top", type=int, default=10, help="slowest nodes to list")
    args = ap.parse_args()
    h, w = (int(v) for v in args.size.lower().split("x"))
    for path in args.models:
        report(path, profile(path, h, w, args.threads), h, w, args.top)


if __name__ == "__main__":
    main()
