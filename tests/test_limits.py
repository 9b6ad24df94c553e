"""Size caps under a real memory limit: a subprocess with ``ulimit -v`` (RLIMIT_AS) gets a pair that
does not fit and a PNG that decodes to 256 MP; each is refused with one line saying what fits,
never a MemoryError or an allocation traceback. The estimate itself is checked against measured
peak memory."""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereorisk.runtime import available_memory_bytes, pair_memory_bytes

from . import crafted, fixtures

EXE = Path(sys.executable).with_name("stereorisk")
CAP = 3 << 30  # address space for the capped runs: the CLI with onnxruntime loaded takes ~0.6 GB of it


def _capped(limit: int):
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    return apply


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("limits")
    ckpt = fixtures.tiny_checkpoint(root / "tiny.pt")
    r = subprocess.run([str(EXE), "export", "--onnx", "--dynamic", "--checkpoint", str(ckpt), "--height", "64",
                        "--width", "96", "--out", str(root / "tiny")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return {"root": root, "pt": ckpt, "onnx": root / "tiny.onnx"}


def _smooth(h: int, w: int) -> np.ndarray:
    """A 12 MP-class image that compresses well (gradients), so the test writes it quickly."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([(x * 255 // w), (y * 255 // h), ((x + y) % 256)], -1).astype(np.uint8)


@pytest.mark.parametrize("model", ["onnx", "pt"])
def test_a_pair_that_does_not_fit_is_refused_with_what_fits(model: str, models: dict, tmp_path: Path) -> None:
    img = _smooth(3000, 4000)  # an ordinary 12 MP photo pair
    for side in ("l", "r"):
        assert cv2.imwrite(str(tmp_path / f"{side}.png"), img)
    out = tmp_path / "out"
    r = subprocess.run([str(EXE), "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", str(models[model]),
                        "--out", str(out)], capture_output=True, text=True, preexec_fn=_capped(CAP), timeout=600)
    assert r.returncode == 1, r.stderr
    assert "a 4000x3000 pair needs about" in r.stderr and "fits" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr and len(r.stderr.strip().splitlines()) <= 2
    assert not out.exists() or not any(out.iterdir())


def test_a_png_that_decodes_to_256_mp_is_refused_from_its_header(models: dict, tmp_path: Path) -> None:
    png = crafted.png_gray_zeros(tmp_path / "big.png", 16000, 16000)
    assert png.stat().st_size < 1 << 20
    r = subprocess.run([str(EXE), "infer", str(png), str(png), "--model", str(models["onnx"]), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, preexec_fn=_capped(CAP), timeout=300)
    assert r.returncode == 1 and "16000x16000 image" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_the_address_space_limit_counts_as_available_memory() -> None:
    code = "from stereorisk.runtime import available_memory_bytes as a; print(a())"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, preexec_fn=_capped(CAP))
    free = int(r.stdout)
    assert 0 < free < CAP
    assert available_memory_bytes() is None or available_memory_bytes() > 0


@pytest.mark.parametrize("model", ["onnx", "pt"])
def test_estimate_covers_measured_peak_memory(model: str, models: dict) -> None:
    """The estimate is an upper bound (within 8x) of the peak RSS growth of one 256x512 pair."""
    # VmHWM, not ru_maxrss: the latter is inherited across fork/exec from this (large) pytest process.
    code = ("import sys, numpy as np\n"
            "from stereorisk.predict import Predictor\n"
            "hwm = lambda: int(open('/proc/self/status').read().split('VmHWM:')[1].split()[0]) * 1024\n"
            "p = Predictor.from_path(sys.argv[1], threads=1)\n"
            "a = np.zeros((256, 512, 3), np.uint8)\n"
            "base = hwm()\n"
            "p(a, a)\n"
            "print(hwm() - base)\n")
    r = subprocess.run([sys.executable, "-c", code, str(models[model])], capture_output=True, text=True)
    measured = int(r.stdout.strip().splitlines()[-1])
    from stereorisk.config import PRESETS

    estimate = pair_memory_bytes(PRESETS["tiny"].to_dict(), 256, 512, "onnxruntime" if model == "onnx" else "torch")
    assert measured <= estimate <= 8 * max(measured, 1 << 20), (measured, estimate)
