"""The runtime path needs no torch: infer, eval and submit with an .onnx model run with torch blocked,
and commands that need torch say which extra brings it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereorisk.runtime import ContractError, DeviceError, Padding, check_contract, contract_metadata

from . import fixtures

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "stereorisk/models/default.onnx"


def run_without_torch(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    """The CLI where any import of torch fails, as on an install without the train extra."""
    return fixtures.run_cli_without("torch", *args, cwd=cwd)


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped model in this tree")
def test_infer_eval_submit_with_onnx_never_import_torch(tmp_path: Path) -> None:
    sample = ROOT / "samples/synthetic"
    r = run_without_torch("infer", str(sample / "left/0007_000000.png"), str(sample / "right/0007_000000.png"),
                          "--out", str(tmp_path / "out"), "--format", "png16,pfm", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    raw = cv2.imread(str(tmp_path / "out/0007_000000_disp.png"), cv2.IMREAD_UNCHANGED)
    pfm = cv2.imread(str(tmp_path / "out/0007_000000_disp.pfm"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and np.abs(raw / 256.0 - pfm).max() <= 0.5 / 256 + 1e-4
    # eval reads infer's own output names, then scores the model itself; submit writes a zip
    r = run_without_torch("eval", "synthetic", "--limit", "1", "--size", "64x128", cwd=tmp_path)
    assert r.returncode == 0 and "EPE" in r.stdout, r.stderr
    r = run_without_torch("submit", "kitti15", str(ROOT / "samples/kitti15"), "--limit", "1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "kitti15_dryrun_1.zip").is_file() and not (tmp_path / "kitti15_submission.zip").exists()


def test_commands_that_need_torch_name_the_extra(tmp_path: Path) -> None:
    for args in (["train", "--steps", "1"], ["export", "--onnx", "--checkpoint", "x.pt"]):
        r = run_without_torch(*args, cwd=tmp_path)
        assert r.returncode == 1 and "stereorisk[train]" in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    # `models` lists the shipped models a runtime-only install runs, then says what the presets need
    r = run_without_torch("models", cwd=tmp_path)
    row = next((ln for ln in r.stdout.splitlines() if ln.startswith("│ default ")), "")
    assert r.returncode == 0 and "Shipped models" in r.stdout and "yes" in row, r.stdout + r.stderr
    assert "stereorisk[train]" in r.stdout and "Model presets" not in r.stdout and "Traceback" not in r.stderr
    (tmp_path / "m.pt").write_bytes(b"not a checkpoint")
    r = run_without_torch("infer", str(ROOT / "samples/synthetic/left/0007_000000.png"),
                          str(ROOT / "samples/synthetic/right/0007_000000.png"), "--model", str(tmp_path / "m.pt"),
                          "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert r.returncode == 1 and "stereorisk[train]" in r.stderr, r.stderr


def test_help_starts_without_torch_or_onnxruntime() -> None:
    code = "import sys; from stereorisk.cli.app import app; print(sorted(m for m in ('torch', 'onnxruntime', 'cv2') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_no_core_module_imports_export_or_cli() -> None:
    import re

    for f in (ROOT / "stereorisk").rglob("*.py"):
        text = f.read_text()
        assert not re.search(r"^\s*(from|import)\s+stereorisk\.(export|cli)\b", text, re.M), f


def test_padding_replicates_right_and_bottom_and_crops_back() -> None:
    img = np.arange(5 * 7 * 3, dtype=np.uint8).reshape(5, 7, 3)
    pad = Padding(5, 7)
    x = pad.pad(img)
    assert x.shape == (1, 3, 32, 32) and x.dtype == np.float32
    np.testing.assert_array_equal(x[0, :, :5, :7], img.transpose(2, 0, 1))
    np.testing.assert_array_equal(x[0, :, 20, 30], img[4, 6])  # edge replication, not zeros
    assert pad.crop(np.zeros((1, 32, 32))).shape == (1, 5, 7)
    assert Padding(64, 96).padded == (64, 96)


def test_contract_round_trip_and_refusals() -> None:
    meta = contract_metadata(config={}, head="risk", solver="bisect", kernel="laplacian", sigma=1.1, max_disp=192.0,
                             iters=11, precision="fp32", outputs=("disparity",), input_dtype="uint8", dynamic=True,
                             size=(64, 64), package_version="0")
    check_contract(meta, "m.onnx")
    assert meta["height"] == "" and meta["outputs"] == "disparity"
    for bad in ({"format": "other"}, {"format_version": "99"}, {"input_layout": "NHWC"}, {"input_dtype": "int16"}):
        with pytest.raises(ContractError):
            check_contract({**meta, **bad}, "m.onnx")


def test_cuda_hint_names_the_extra(monkeypatch) -> None:
    import onnxruntime as ort

    from stereorisk import runtime

    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CPUExecutionProvider"])
    with pytest.raises(DeviceError, match=r"stereorisk\[cuda\]"):
        runtime.ort_session(SHIPPED, "cuda")


def test_tensorrt_engines_are_cached_per_model_bytes(tmp_path) -> None:
    import hashlib

    from stereorisk.runtime import TENSORRT_CACHE, tensorrt_cache_dir

    a, b = b"model one" * 100, b"model one" * 99 + b"model two"  # one structure, other weights: other bytes
    (tmp_path / "a.onnx").write_bytes(a)
    assert tensorrt_cache_dir(a) == tensorrt_cache_dir(tmp_path / "a.onnx")
    assert tensorrt_cache_dir(a) != tensorrt_cache_dir(b)
    assert tensorrt_cache_dir(b) == TENSORRT_CACHE / hashlib.sha256(b).hexdigest()[:32]


def test_a_checkpoints_calibration_is_read_checked_and_applied_as_hand_computed() -> None:
    """Issue 52, point 1: ``Calibration.from_checkpoint`` takes the tables ``export --weights
    --calibrate-*`` store (refusing a malformed one) and ``apply`` maps raw outputs as the numbers
    worked out here: the risk through the table's knots (or times the one factor), each interval
    tail scaled around the median."""
    from stereorisk.errors import StereoRiskError
    from stereorisk.runtime.contract import Calibration

    ckpt = {"risk_scale": 2.0, "risk_table": [[0.0, 1.0, 3.0], [0.5, 1.5, 2.0]],
            "interval_scales": {0.9: [2.0, 0.5], "0.5": [1.0, 1.0]},
            "interval_calibration": {"level": 0.9, "levels": [[0.5, 1.0, 0.4], [0.9, 2.0, 0.5]]}}
    cal = Calibration.from_checkpoint(ckpt, "m.pt", 0.9)
    assert (cal.risk_scale, cal.interval, cal.interval_scale) == (2.0, 0.9, (2.0, 0.5))
    assert cal.risk_table == ((0.0, 1.0, 3.0), (0.5, 1.5, 2.0)) and cal.interval_levels[1] == (0.9, 2.0, 0.5)
    assert Calibration.from_checkpoint(ckpt, "m.pt", 0.8).interval_scale is None  # no fit at that level
    assert Calibration.from_checkpoint({}, "m.pt") == Calibration()
    maps = {"disparity": np.array([[10.0, 20.0]], np.float32), "risk": np.array([[0.5, 2.0]], np.float32),
            "lower": np.array([[9.0, 16.0]], np.float32), "upper": np.array([[12.0, 21.0]], np.float32)}
    out = cal.apply({k: v.copy() for k, v in maps.items()})
    # risk 0.5 lies halfway from knot 0 to 1: 0.5 + 0.5 * (1.5 - 0.5) = 1.0; 2.0 halfway from 1 to 3: 1.75
    np.testing.assert_allclose(out["risk"], [[1.0, 1.75]])
    # lower: median - 2 * (median - lower) = 10 - 2, 20 - 8; upper: median + 0.5 * (upper - median) = 11, 20.5
    np.testing.assert_allclose(out["lower"], [[8.0, 12.0]])
    np.testing.assert_allclose(out["upper"], [[11.0, 20.5]])
    np.testing.assert_array_equal(out["disparity"], maps["disparity"])
    scaled = Calibration(risk_scale=2.0).apply({"disparity": maps["disparity"], "risk": maps["risk"].copy()})
    np.testing.assert_allclose(scaled["risk"], [[1.0, 4.0]])  # the older one-factor calibration
    for bad in ({"risk_table": [[0.0, 1.0], [2.0, 1.0]]}, {"risk_scale": "2"}, {"interval_scales": {1.5: [1.0, 1.0]}}):
        with pytest.raises(StereoRiskError, match="m.pt"):
            Calibration.from_checkpoint(bad, "m.pt", 0.9)
