"""``--device auto`` on a CPU: OpenVINO or onnxruntime's CPU provider, whichever runs this model
faster on this CPU, measured (issue 56).

Which is faster depends on the CPU and the network, not on the vendor alone: on a 2-core AMD EPYC
(AVX2, no VNNI) OpenVINO fp32 ran the shipped model at 384x1248 in 2.16 s against onnxruntime's 3.18 s,
yet ``auto`` used to pick OpenVINO on Intel CPUs only. So the first ``auto`` run of a model on a CPU
times both on one random pair (at the export's static size, else 256x512; one warm-up each, then the
faster of two runs), keeps the faster and says why; the choice is cached beside OpenVINO's compiled
models, keyed by the model's SHA-256, the CPU (model name, flags, cores) and the thread count, so
later runs skip the measurement (and OpenVINO's compile, which ``ov_cache`` keeps).

``STEREORISK_AUTO_MEASURE=off`` keeps the vendor rule (OpenVINO first on Intel only): the test suite
sets it, and ``tests/test_autopick.py`` turns it on.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from stereorisk.runtime.ov_cache import cache_root

MEASURE_SIZE = (256, 512)  # px (H, W): a frame big enough that per-call overheads do not decide
TIE = 0.05  # within 5 %: onnxruntime (no compile on a new size, no second runtime's memory)
MAX_CACHE_BYTES = 4096


@dataclass(frozen=True)
class Pick:
    """``device`` (``openvino`` or ``cpu``), the milliseconds each took (None: not measured) and
    ``reason``: one line saying what was chosen and why."""

    device: str
    openvino_ms: float | None
    cpu_ms: float | None
    reason: str


def measuring() -> bool:
    """Whether ``auto`` measures (``STEREORISK_AUTO_MEASURE`` is not ``off``) on this machine (x86)."""
    return os.environ.get("STEREORISK_AUTO_MEASURE", "").lower() != "off" and \
        platform.machine().lower() in ("x86_64", "amd64", "i686", "x86")


def cpu_key(threads: int | None) -> str:
    """What the choice depends on besides the model: the CPU's model name and flags, its cores, the threads."""
    try:
        info = Path("/proc/cpuinfo").read_text(errors="replace")
        model = next((ln for ln in info.splitlines() if ln.startswith("model name")), "")
        flags = next((ln for ln in info.splitlines() if ln.startswith("flags")), "")
    except OSError:
        model, flags = platform.processor(), ""
    text = f"{model}|{flags}|{os.cpu_count()}|{threads}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _cache_file(digest: str, precision: str, threads: int | None) -> Path | None:
    root = cache_root()
    return None if root is None else root / "auto" / f"{digest}-{cpu_key(threads)}-{precision}.json"


def _cached(path: Path | None) -> Pick | None:
    """A cached choice, or None where there is none or it is not one we wrote (never trusted as is)."""
    if path is None or not path.is_file() or path.is_symlink() or path.stat().st_size > MAX_CACHE_BYTES:
        return None
    try:
        d = json.loads(path.read_text())
        ov, cpu = float(d["openvino_ms"]), float(d["cpu_ms"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if d.get("device") not in ("openvino", "cpu") or not (np.isfinite(ov) and np.isfinite(cpu) and ov > 0 and cpu > 0):
        return None
    return _pick(ov, cpu, cached=True)


def _pick(ov_ms: float, cpu_ms: float, cached: bool = False) -> Pick:
    faster = ov_ms < cpu_ms * (1 - TIE)
    ratio = cpu_ms / ov_ms if faster else ov_ms / cpu_ms
    where = "cached measurement" if cached else "measured now"
    if faster:
        reason = (f"OpenVINO, {ratio:.2f}x faster than onnxruntime's CPU provider on this CPU ({ov_ms:.0f} vs "
                  f"{cpu_ms:.0f} ms a frame; {where})")
    else:
        reason = (f"onnxruntime's CPU provider: OpenVINO was not faster on this CPU ({cpu_ms:.0f} vs {ov_ms:.0f} ms a "
                  f"frame; {where})")
    return Pick("openvino" if faster else "cpu", ov_ms, cpu_ms, reason)


def _store(path: Path | None, pick: Pick) -> None:
    if path is None:
        return
    from stereorisk.io import atomic_path  # here: stereorisk.io imports OpenCV, which `--help` never needs

    try:
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        with atomic_path(path) as tmp:  # a reader never sees half an entry
            tmp.write_text(json.dumps({"device": pick.device, "openvino_ms": pick.openvino_ms, "cpu_ms": pick.cpu_ms}))
    except OSError:  # a read-only cache: measure again next time
        pass


def time_ms(run: Callable[[np.ndarray, np.ndarray], object], size: tuple[int, int], np_dtype, repeats: int = 2) -> float:
    """The fastest of ``repeats`` runs (ms) on one random pair of ``size`` (H, W), after a warm-up."""
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 256, (1, 3, *size)).astype(np_dtype) for _ in range(2))
    run(left, right)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        run(left, right)
        best = min(best, (time.perf_counter() - t0) * 1000.0)
    return best


def choose(digest: str, precision: str, threads: int | None, size: tuple[int, int] | None,
           openvino: Callable[[], Callable], cpu: Callable[[], Callable], np_dtype) -> Pick:
    """The faster of the two backends for one model (:class:`Pick`), from the cache or measured:
    ``openvino()`` / ``cpu()`` open each and return its ``run(left, right)`` on ``[1,3,H,W]`` arrays."""
    path = _cache_file(digest, precision, threads)
    cached = _cached(path)
    if cached is not None:
        return cached
    at = size or MEASURE_SIZE
    pick = _pick(time_ms(openvino(), at, np_dtype), time_ms(cpu(), at, np_dtype))
    _store(path, pick)
    return pick


__all__ = ["MEASURE_SIZE", "Pick", "choose", "cpu_key", "measuring", "time_ms"]
