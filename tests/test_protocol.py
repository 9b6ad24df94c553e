"""One interface for every predictor (issue 52, point 3): the networks, SGBM and a plain function
are StereoModels, so eval / infer / submit ask them, never probe them; SGBM's size check is its
real memory need (measured here, in a process of its own)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from stereorisk.errors import StereoRiskError
from stereorisk.runtime import sgbm as sgbm_module
from stereorisk.runtime.protocol import FunctionModel, StereoModel, as_stereo_model
from stereorisk.runtime.sgbm import SGBM


def test_networks_sgbm_and_functions_are_stereo_models() -> None:
    from stereorisk.runtime.predict import Predictor

    net = Predictor.from_path(risk=True)  # the shipped export
    assert isinstance(net, StereoModel) and net.risk and net.last_matched is None and net.describe() == ""
    classic = SGBM()
    assert isinstance(classic, StereoModel) and not classic.risk and classic.interval is None
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (64, 128, 3), dtype=np.uint8)
    right = np.roll(left, -4, axis=1)
    classic.predict(left, right)
    assert classic.last_matched is not None and classic.last_matched.shape == (64, 128)
    assert "searched" in classic.describe()

    wrapped = as_stereo_model(lambda a, b: np.full(a.shape[:2], 3.0))
    assert isinstance(wrapped, FunctionModel) and isinstance(wrapped, StereoModel)
    disp, risk = wrapped.predict(left, right)
    assert risk is None and disp.dtype == np.float32 and float(disp.mean()) == 3.0
    assert as_stereo_model(classic) is classic
    with pytest.raises(StereoRiskError, match="StereoModel or a function"):
        as_stereo_model(42)


def test_sgbm_refuses_a_pair_its_cost_volume_cannot_fit(monkeypatch) -> None:
    classic = SGBM()
    classic.check_size(384, 1248)  # a KITTI pair: a few hundred MB
    monkeypatch.setattr(sgbm_module, "available_memory_bytes", lambda: 1 << 30)
    with pytest.raises(StereoRiskError, match=r"needs about \d+\.\d GB .* GB is free: downscale"):
        classic.check_size(8000, 10000)  # 80 MP: ~70 GB of int16 costs in the hh mode
    with pytest.raises(StereoRiskError, match="smaller than the minimum"):
        classic.check_size(64, 40)


def test_sgbm_memory_estimate_covers_what_opencv_allocates() -> None:
    """The estimate against the peak resident memory of one hh match (another process, nothing else
    allocating), three times: at least what OpenCV took in each, at most 2.5x the least of them
    (OpenCV 5.1 takes 4.0-4.1 bytes per row x matched column x disparity at 512-2048 px; the estimate
    is 6 bytes per row x column x (disparities + 16))."""
    # VmHWM (this process image's own peak), not getrusage's ru_maxrss: Linux carries the parent's
    # peak across fork and exec into it (under a long pytest run, several GB before any work)
    code = """
import numpy as np
from stereorisk.runtime.sgbm import SGBM, num_disparities, sgbm_memory_bytes

def status(key):
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith(key))

h, w = 1024, 1024
rng = np.random.default_rng(0)
left = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
right = np.roll(left, -20, axis=1)
matcher = SGBM(max_disp=192, mode="hh").matcher(w, 192)
base = status("VmRSS:")
matcher.compute(left, right)
print(status("VmHWM:") - base, sgbm_memory_bytes("hh", h, w, num_disparities(w, 192)))
"""
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120) for _ in range(3)]
    assert all(r.returncode == 0 for r in runs), runs[0].stderr
    pairs = [tuple(int(v) for v in r.stdout.split()) for r in runs]
    measured, estimate = [m for m, _ in pairs], pairs[0][1]
    assert min(measured) > 400e6  # the volume really was allocated (1024 x 1024 x 192 x 2 x 2 bytes ~ 800 MB)
    # every run within the estimate, and the estimate not wasteful: at most 2.5x the least it took
    assert max(measured) <= estimate <= 2.5 * min(measured), (measured, estimate)


def test_model_info_is_a_typed_value_every_reader_uses_by_attribute() -> None:
    """Issue 52, point 1: ``Predictor.info`` is a frozen ModelInfo; the shipped model's says what
    its exported contract says; it still reads as a mapping; no library or CLI code reads it as a
    dict."""
    import dataclasses
    import json
    import re
    from pathlib import Path

    from stereorisk.runtime.contract import ModelContract
    from stereorisk.runtime.info import ModelInfo
    from stereorisk.runtime.predict import DEFAULT_MODEL, Predictor

    onnx = pytest.importorskip("onnx")
    meta = {p.key: p.value for p in onnx.load(str(DEFAULT_MODEL), load_external_data=False).metadata_props}
    contract = ModelContract.from_metadata(meta, DEFAULT_MODEL)
    info = Predictor.from_path(DEFAULT_MODEL).info
    assert isinstance(info, ModelInfo) and info.max_disp == contract.max_disp and info.head == contract.head
    assert info.model == str(DEFAULT_MODEL) and info.format == "onnx" and "CPU" in info.provider
    assert info["max_disp"] == info.max_disp and dict(info)["provider"] == info.provider and "max_disp" in info
    json.dumps(dict(info), default=str)  # reports write it
    with pytest.raises(dataclasses.FrozenInstanceError):
        info.max_disp = 1.0
    with pytest.raises(StereoRiskError, match="no field bogus"):
        ModelInfo.of({"bogus": 1})
    assert isinstance(SGBM().info, ModelInfo) and SGBM().info.fitted_range and SGBM(max_disp=64).info.max_disp == 64
    assert isinstance(FunctionModel(lambda left, right: left[..., 0]).info, ModelInfo)
    root = Path(__file__).resolve().parents[1]
    dict_reads = re.compile(r"\.info(\.get\(|\[)")
    for folder in ("stereorisk", "cli", "export"):
        for path in (root / folder).rglob("*.py"):
            for n, line in enumerate(path.read_text().splitlines(), 1):
                assert not dict_reads.search(line.split("#")[0]), f"{path}:{n}: {line.strip()}"
