"""Tolerances of the tests that compare two kernels' outputs, each with its basis.

Two computations that run different kernels (PyTorch eager, TorchScript, torch.export,
onnxruntime, OpenVINO; fp32 or bf16) differ by rounding, and the kernels differ by CPU: CI runs on
whichever machine a session gets, an Intel Xeon (AVX-512, AMX-BF16) or an AMD EPYC (AVX2 only).
Every limit here holds on both; the measured values behind them are in docs/tolerances.md. A
comparison of bit-identical paths (the same kernel on the same input) uses ``array_equal``, not
a tolerance.

``STEREORISK_TOLERANCE_LOG=FILE`` makes :func:`check` append each measured value and its limit to
FILE (JSON lines), so the margins can be re-measured on a new machine:
``STEREORISK_TOLERANCE_LOG=/tmp/tol.jsonl python -m pytest`` then ``python tests/tolerances.py
/tmp/tol.jsonl``.
"""

from __future__ import annotations

import json
import os
import platform
import sys

import numpy as np

from stereorisk.export.verify import GATE_BAD1, GATE_P999

# An fp32 export (ONNX, TorchScript, .pt2) or another fp32 runtime (OpenVINO) against PyTorch eager
# or onnxruntime: the product's own export gate (stereorisk.export.verify), on the test's own pairs.
# A bisection decision that flips between runtimes moves a pixel by a bracket step, so the gate is a
# 99.9th percentile plus no pixel off by more than 1 px, never the maximum.
GATE = (GATE_P999, GATE_BAD1)

# Each fp32 runtime against a float64 evaluation of the same network: half the gate, so that two
# runtimes that each meet it also meet the gate between them (issue 33).
FLOAT64_P999 = GATE_P999 / 2

# The cost volume alone (one sampling op) between onnxruntime, OpenVINO compiled at a static size
# and eager: one fp32 rounding of a product of two fp32 features (measured <= 5e-7 on both kinds).
VOLUME_MAX = 1e-6

# The soft-argmin of 192 fp32 probabilities against its float64 evaluation from the same cost:
# softmax and a 192-term sum, relative rounding ~1e-6 of values up to 191 px (measured ~1e-4 px).
SOFT_ARGMIN_MAX = 2e-3  # px

# Gradients of the same network by two exact routes in fp32 (accumulated micro-batches against one
# batch; activation checkpointing against none): the same kernels with reductions in another order,
# a relative difference of a few fp32 ulps times the reduction length.
GRAD_RTOL, GRAD_ATOL = 1e-4, 1e-6

# A 16-bit PNG stores disparity x 256 rounded: half a step, plus float32 rounding of the division.
PNG16_MAX = 0.5 / 256 + 1e-6  # px


def gate_failures(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """``(p99.9 of |a - b| in px, percent of pixels off by more than 1 px)``; a non-finite
    difference counts as off by more than 1 px, as in the export gate."""
    diff = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    return float(np.percentile(np.nan_to_num(diff, nan=np.inf), 99.9)), 100.0 * float((~(diff <= 1.0)).mean())


def check(value: float, limit: float, what: str) -> None:
    """Assert ``value <= limit`` (logged with :data:`STEREORISK_TOLERANCE_LOG`), saying ``what``."""
    log = os.environ.get("STEREORISK_TOLERANCE_LOG")
    if log:
        with open(log, "a") as f:
            f.write(json.dumps({"test": os.environ.get("PYTEST_CURRENT_TEST", "").split(" ")[0], "what": what,
                                "value": float(value), "limit": float(limit), "cpu": cpu_name()}) + "\n")
    assert value <= limit, f"{what}: {value:.3g} > {limit:.3g}"


def assert_gate(a: np.ndarray, b: np.ndarray, what: str) -> None:
    """The export gate (:data:`GATE`) between two fp32 disparity (or risk) maps, in px."""
    p999, bad1 = gate_failures(a, b)
    check(p999, GATE[0], f"{what} (p99.9 px)")
    check(bad1, GATE[1], f"{what} (% > 1 px)")


def cpu_name() -> str:
    """The CPU's model name and whether it has AVX-512 / AMX (the kernels' families)."""
    name, flags = platform.processor() or "cpu", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and name in ("cpu", "x86_64", ""):
                    name = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    kinds = [f for f in ("avx512f", "amx_bf16") if f in flags] or (["avx2"] if "avx2" in flags else [])
    return f"{name} ({', '.join(kinds) or 'no AVX2'})"


if __name__ == "__main__":  # the margins table of a logged run
    rows = [json.loads(line) for line in open(sys.argv[1])]
    worst: dict[tuple[str, str], dict] = {}
    for r in rows:
        key = (r["test"], r["what"])
        if key not in worst or r["value"] > worst[key]["value"]:
            worst[key] = r
    print(f"CPU: {rows[0]['cpu'] if rows else '?'}\n")
    print("| test | comparison | measured | limit |\n|---|---|---:|---:|")
    for (test, what), r in sorted(worst.items()):
        print(f"| `{test.split('::')[-1]}` | {what} | {r['value']:.3g} | {r['limit']:.3g} |")
