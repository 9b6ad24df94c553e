"""Backends other than onnxruntime's CPU provider: OpenVINO fp32 against onnxruntime (its gate),
bf16 eager against fp32 on trained weights (its gate), what ``--device auto`` picks, and the
TensorRT path's errors (no TensorRT here)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stereorisk import runtime
from stereorisk.runtime import devices, exported
from stereorisk.runtime import DeviceError, device_candidates, open_exported

from . import fixtures
from .tolerances import VOLUME_MAX, assert_gate, check

EXE = Path(sys.executable).with_name("stereorisk")
SHIPPED_PT = Path(__file__).resolve().parents[1] / "stereorisk" / "models" / "default.pt"
needs_openvino = pytest.mark.skipif(not runtime.openvino_available(), reason="OpenVINO not installed (stereorisk[openvino])")


@pytest.fixture(scope="module")
def onnx_model(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("backends")
    ckpt = fixtures.tiny_checkpoint(root / "tiny.pt")
    r = subprocess.run([str(EXE), "export", "--onnx", "--dynamic", "--checkpoint", str(ckpt), "--height", "64", "--width", "96",
                        "--out", str(root / "tiny")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return root / "tiny.onnx"


def _inputs(s: dict) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic scene's ``[H,W,3]`` views as the exported models' float32 ``[1,3,H,W]`` inputs."""
    return tuple(np.ascontiguousarray(s[k].transpose(2, 0, 1)[None], np.float32) for k in ("left", "right"))


def _pair(seed: int, h: int = 256, w: int = 320) -> tuple[np.ndarray, np.ndarray]:
    from stereorisk.data import SyntheticStereo

    return _inputs(SyntheticStereo(1, seed=seed, height=h, width=w, max_disp=64.0)[0])


def _assert_bf16_gate(fp32, bf16, h: int, w: int) -> None:
    """The bf16 gate (``stereorisk.export.verify``) measured here on 2 trained-range scenes:
    ``fp32`` / ``bf16`` map (left, right) [1,3,H,W] arrays to a disparity map (px). At most
    GATE_BF16_BAD1 % of pixels more than 1 px from fp32, EPE against ground truth at most
    GATE_BF16_EPE % above fp32's, and not bit-identical (bf16 really ran)."""
    from stereorisk.data import SyntheticStereo
    from stereorisk.export.verify import GATE_BF16_BAD1, GATE_BF16_EPE

    moved, err32, err16 = [], [], []
    for s in SyntheticStereo(2, seed=77, height=h, width=w, max_disp=192.0):
        left, right = _inputs(s)
        a, b = (np.asarray(f(left, right), np.float64).reshape(h, w) for f in (fp32, bf16))
        valid = s["valid"].astype(bool)
        moved.append(np.abs(a - b).ravel())
        err32.append(np.abs(a - s["disp"])[valid])
        err16.append(np.abs(b - s["disp"])[valid])
    moved_all = np.concatenate(moved)
    assert moved_all.max() > 0, "bf16 gave bit-identical maps: it did not run"
    share = 100 * float((moved_all > 1).mean())
    epe32, epe16 = float(np.concatenate(err32).mean()), float(np.concatenate(err16).mean())
    assert share <= GATE_BF16_BAD1 and epe16 <= epe32 * (1 + GATE_BF16_EPE / 100), (share, epe32, epe16)


@needs_openvino
def test_openvino_fp32_matches_onnxruntime_within_the_gate(onnx_model: Path) -> None:
    ort_model, ov_model = open_exported(onnx_model, device="cpu"), open_exported(onnx_model, device="openvino")
    assert ov_model.provider.startswith("OpenVINO") and ov_model.outputs == ort_model.outputs
    for seed in range(3):
        left, right = _pair(seed)
        assert_gate(ov_model.run(left, right), ort_model.run(left, right), "openvino fp32 vs onnxruntime")


@needs_openvino
def test_openvino_fp32_samples_the_cost_volume_like_onnxruntime_at_dynamic_sizes(tmp_path: Path) -> None:
    """The cost volume of a graph exported with symbolic H and W (as ``--dynamic``): OpenVINO
    compiled with symbolic sizes computes the sampling grid with a different rounding (~1e-4 off
    onnxruntime, which agrees with eager to ~5e-7); the fp32 runner compiles at the pair's size."""
    import torch

    from stereorisk.runtime.ov_backend import StaticFP32
    from stereorisk.nn.volume import concat_volume

    class Volume(torch.nn.Module):
        def forward(self, left, right):
            return concat_volume(left, right, torch.arange(48, dtype=torch.float32).view(1, -1, 1, 1))

    g = torch.Generator().manual_seed(0)
    left, right = (torch.randn(1, 8, 96, 312, generator=g) for _ in range(2))
    path = tmp_path / "volume.onnx"
    axes = {"left": {2: "h", 3: "w"}, "right": {2: "h", 3: "w"}}
    torch.onnx.export(Volume(), (left, right), str(path), input_names=["left", "right"], output_names=["volume"],
                      opset_version=17, dynamo=False, dynamic_axes=axes)
    import onnxruntime as ort

    feeds = {"left": left.numpy(), "right": right.numpy()}
    ref = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
    with torch.no_grad():
        check(np.abs(ref - Volume()(left, right).numpy()).max(), VOLUME_MAX, "volume: onnxruntime vs eager")
    got = StaticFP32(path.read_bytes())(feeds["left"], feeds["right"], ("volume",))["volume"]
    check(np.abs(got - ref).max(), VOLUME_MAX, "volume: openvino static vs onnxruntime")


@needs_openvino
def test_infer_device_openvino_from_the_cli(onnx_model: Path, tmp_path: Path) -> None:
    img = fixtures.rgb(np.random.default_rng(0), 250, 300)  # padded 256x320: OpenVINO's minimum is 256 per side
    fixtures.write_rgb(tmp_path / "l.png", img)
    fixtures.write_rgb(tmp_path / "r.png", np.roll(img, -3, axis=1))
    maps, said = {}, {}
    for dev in ("openvino", "cpu"):
        r = subprocess.run([str(EXE), "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", str(onnx_model),
                            "--device", dev, "--format", "npy", "--out", str(tmp_path / dev)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        maps[dev], said[dev] = np.load(tmp_path / dev / "l_disp.npy"), r.stdout
    assert "OpenVINO" in said["openvino"] and "CPUExecutionProvider" in said["cpu"]
    assert_gate(maps["openvino"], maps["cpu"], "infer --device openvino vs cpu")


@pytest.mark.skipif(not SHIPPED_PT.is_file(), reason="no shipped checkpoint")
def test_bf16_eager_matches_fp32_on_trained_weights() -> None:
    from stereorisk.runtime.predict import Predictor
    from stereorisk.train.loop import cpu_supports_bf16

    if not cpu_supports_bf16():
        with pytest.raises(ValueError, match="no native bf16"):
            Predictor.from_path(SHIPPED_PT, precision="bf16")
        pytest.skip("this CPU has no native bf16")
    fp32, bf16 = Predictor.from_path(SHIPPED_PT), Predictor.from_path(SHIPPED_PT, precision="bf16")
    assert bf16.info["provider"] == "torch cpu bf16"
    _assert_bf16_gate(*(lambda l, r, p=p: p(l[0].transpose(1, 2, 0), r[0].transpose(1, 2, 0)) for p in (fp32, bf16)), 128, 256)


def test_auto_prefers_gpu_then_openvino_then_cpu(monkeypatch) -> None:
    import onnxruntime as ort

    monkeypatch.setattr(ort, "get_available_providers", lambda: ["TensorrtExecutionProvider", "CUDAExecutionProvider",
                                                                 "CPUExecutionProvider"])
    monkeypatch.setattr(devices, "_nvidia_gpu_possible", lambda: True)
    monkeypatch.setattr(devices, "_intel_cpu", lambda: True)
    monkeypatch.setattr(devices, "openvino_available", lambda: True)
    assert device_candidates("auto") == ["tensorrt", "cuda", "openvino", "cpu"]
    monkeypatch.setattr(devices, "_nvidia_gpu_possible", lambda: False)  # no driver: GPU providers are skipped
    assert device_candidates("auto") == ["openvino", "cpu"]
    monkeypatch.setattr(devices, "openvino_available", lambda: False)
    assert device_candidates("auto") == ["cpu"]
    assert device_candidates("openvino") == ["openvino"]


def test_auto_falls_back_past_backends_that_do_not_start(onnx_model: Path, monkeypatch) -> None:
    monkeypatch.setattr(exported, "device_candidates", lambda device: ["tensorrt", "cuda", "cpu"])
    opened = open_exported(onnx_model, device="auto")  # no GPU here: TensorRT and CUDA fail, the CPU runs it
    assert opened.provider == "CPUExecutionProvider"


def test_tensorrt_errors_are_one_line(onnx_model: Path, tmp_path: Path, monkeypatch) -> None:
    import onnxruntime as ort

    with pytest.raises(DeviceError, match="could not start its TensorRT provider|has no TensorRT"):
        open_exported(onnx_model, device="tensorrt")
    monkeypatch.setattr(ort, "get_available_providers", lambda: ["CPUExecutionProvider"])
    with pytest.raises(DeviceError, match="has no TensorRT execution provider"):
        runtime.ort_session(onnx_model, "tensorrt")
    monkeypatch.undo()
    img = fixtures.rgb(np.random.default_rng(1), 40, 70)
    fixtures.write_rgb(tmp_path / "l.png", img)
    ckpt = fixtures.tiny_checkpoint(tmp_path / "tiny.pt")
    for model, message in ((onnx_model, "TensorRT"), (ckpt, "runs exported .onnx models")):
        r = subprocess.run([str(EXE), "infer", str(tmp_path / "l.png"), str(tmp_path / "l.png"), "--model", str(model),
                            "--device", "tensorrt", "--out", str(tmp_path / "o")], capture_output=True, text=True)
        assert r.returncode == 1 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_precision_bf16_of_an_onnx_model_says_what_runs_it(onnx_model: Path) -> None:
    with pytest.raises(DeviceError, match="bf16 runs .pt checkpoints"):
        open_exported(onnx_model, device="cpu", precision="bf16")


SHIPPED_ONNX = SHIPPED_PT.with_suffix(".onnx")


@needs_openvino
@pytest.mark.skipif(not SHIPPED_ONNX.is_file(), reason="no shipped model")
def test_openvino_bf16_keeps_the_sensitive_stages_fp32_and_passes_its_gate() -> None:
    if not runtime.openvino_bf16_available():
        with pytest.raises(DeviceError, match="no native bf16"):
            open_exported(SHIPPED_ONNX, device="openvino", precision="bf16")
        pytest.skip("this CPU has no native bf16")
    from stereorisk.runtime.ov_backend import runtime_precisions

    fp32 = open_exported(SHIPPED_ONNX, device="openvino")
    bf16 = open_exported(SHIPPED_ONNX, device="openvino", precision="bf16")
    _assert_bf16_gate(fp32.run, bf16.run, 256, 384)
    left, right = _pair(3, 256, 384)
    from stereorisk.runtime.ov_backend import StagedBF16

    runner = StagedBF16(SHIPPED_ONNX.read_bytes())
    compiled = runner.stages(tuple(left.shape))
    assert [k for *_, k in compiled] == ["f32", "bf16", "f32", "bf16", "f32", "bf16", "f32"]
    for *_, c, kind in compiled:  # what the compiled stages really run
        precisions = runtime_precisions(c)
        if kind == "bf16":
            assert "bf16" in precisions.get("Convolution", set())
        else:
            assert not any("bf16" in v for v in precisions.values()), precisions
    sensitive = {t for *_, c, kind in compiled if kind == "f32" for t in runtime_precisions(c)}
    assert {"GridSample", "Softmax"} <= sensitive


@needs_openvino
def test_small_pairs_on_openvino(onnx_model: Path) -> None:
    """Below 256 px per side (the pyramid pooling's 64-cell window at 1/4 resolution) OpenVINO cannot
    run the graph: explicit --device openvino says so, auto runs such pairs on onnxruntime's CPU."""
    left, right = _pair(0, 64, 96)
    with pytest.raises(ValueError, match="at least 256 px per side"):
        open_exported(onnx_model, device="openvino").run(left, right)
    auto = open_exported(onnx_model, device="auto")
    if auto.provider.startswith("OpenVINO"):
        np.testing.assert_allclose(auto.run(left, right), open_exported(onnx_model, device="cpu").run(left, right))


@needs_openvino
def test_export_verifies_the_onnx_on_openvino_too(tmp_path: Path) -> None:
    import torch

    from stereorisk import build_model
    from stereorisk.export.pipeline import ExportOptions, export_model

    torch.manual_seed(0)
    result = export_model(build_model("tiny"), ExportOptions(formats=("onnx",), height=256, width=256, out=tmp_path / "m"),
                          base=tmp_path / "m")
    checks = result.checks[tmp_path / "m.onnx"]
    assert {c.fmt for c in checks} == {"onnx", "onnx@openvino"} and all(c.passed for c in checks)


@needs_openvino
@pytest.mark.skipif(not SHIPPED_PT.is_file(), reason="no shipped checkpoint")
def test_export_check_bf16_gates_openvino_bf16_on_trained_weights(tmp_path: Path) -> None:
    if not runtime.openvino_bf16_available():
        pytest.skip("this CPU has no native bf16")
    r = subprocess.run([str(EXE), "export", "--onnx", "--check-bf16", "--strict", "--checkpoint", str(SHIPPED_PT),
                        "--height", "256", "--width", "384", "--out", str(tmp_path / "m")], capture_output=True, text=True,
                       env={**os.environ, "COLUMNS": "250"})
    assert r.returncode == 0, r.stdout + r.stderr
    rows = [line for line in r.stdout.splitlines() if "openvino-bf16" in line and "│" in line]
    assert rows and all("yes" in line for line in rows), r.stdout
    epe = re.search(r"EPE vs ground truth ([\d.]+) px, fp32 eager ([\d.]+) px \(([+-][\d.]+) %", r.stdout)
    assert epe, r.stdout
    bf16, fp32, change = map(float, epe.groups())
    assert 0 < bf16 < 50 and 0 < fp32 < 50 and abs(change - 100 * (bf16 / fp32 - 1)) < 0.1  # printed figures agree


@needs_openvino
@pytest.mark.skipif(not SHIPPED_ONNX.is_file(), reason="no shipped model")
def test_bf16_gate_rejects_openvino_with_the_whole_graph_in_bf16(monkeypatch) -> None:
    """The gate's reason to exist: sampling and softmax in bf16 (every op marked a network layer, so
    one bf16 stage) must fail it on trained weights, where the staged split passes."""
    if not runtime.openvino_bf16_available():
        pytest.skip("this CPU has no native bf16")
    from stereorisk.runtime import ov_backend
    from stereorisk.nn.checkpoint import model_from_checkpoint
    from stereorisk.export.pipeline import ExportOptions, configure
    from stereorisk.export.verify import verify_bf16

    model = configure(model_from_checkpoint(SHIPPED_PT)[0], ExportOptions(risk=True, interval=0.9))  # as the shipped file was exported
    staged = {c.output: c for c in verify_bf16(SHIPPED_ONNX, model, 256, 384)}
    real_kind = ov_backend._kind
    monkeypatch.setattr(ov_backend, "_kind", lambda op: "skip" if real_kind(op) == "skip" else "bf16")
    assert len(ov_backend.StagedBF16(SHIPPED_ONNX.read_bytes()).stages((1, 3, 256, 384))) == 1  # really one bf16 graph
    whole = {c.output: c for c in verify_bf16(SHIPPED_ONNX, model, 256, 384)}
    assert staged["disparity"].passed and not whole["disparity"].passed, (staged, whole)
    assert whole["disparity"].bad1 > 2 * staged["disparity"].bad1  # fails on the moved share, not by a hair


@pytest.mark.skipif(not SHIPPED_PT.is_file(), reason="no shipped checkpoint")
def test_torchscript_bf16_matches_fp32_on_trained_weights(tmp_path: Path) -> None:
    from stereorisk.train.loop import cpu_supports_bf16

    r = subprocess.run([str(EXE), "export", "--torchscript", "--checkpoint", str(SHIPPED_PT), "--height", "128", "--width", "256",
                        "--out", str(tmp_path / "m")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    if not cpu_supports_bf16():
        with pytest.raises(DeviceError, match="no native bf16"):
            open_exported(tmp_path / "m.ts", precision="bf16", trusted=True)
        pytest.skip("this CPU has no native bf16")
    fp32, bf16 = open_exported(tmp_path / "m.ts", trusted=True), open_exported(tmp_path / "m.ts", precision="bf16", trusted=True)
    assert bf16.provider == "torch cpu bf16"
    _assert_bf16_gate(fp32.run, bf16.run, 128, 256)


def test_bf16_gate_conditions_and_non_finite_values() -> None:
    """The gate's arithmetic on hand-made differences: the moved share, the EPE condition against
    ground truth, and a NaN (in the map or its EPE) counted as a failure, never a pass."""
    from stereorisk.export.verify import GATE_BF16_BAD1, GATE_BF16_EPE, _measured

    def check(moved: float, epe: float, ref: float = 4.0, nan: bool = False):
        diff = np.zeros(10_000)
        diff[: int(moved * 100)] = 2.0  # moved % of the pixels by 2 px
        if nan:
            diff[-1] = np.nan
        c = _measured("onnx@openvino-bf16", 1, 1, diff, batch=1, precision="bf16", output="disparity")
        c.gt_epe, c.ref_gt_epe = epe, ref
        return c

    assert check(GATE_BF16_BAD1 - 0.5, 4.0).passed
    assert not check(GATE_BF16_BAD1 + 0.5, 4.0).passed
    assert check(1.0, 4.0 * (1 + (GATE_BF16_EPE - 0.5) / 100)).passed
    assert not check(1.0, 4.0 * (1 + (GATE_BF16_EPE + 0.5) / 100)).passed
    assert check(1.0, 3.0).passed  # more accurate than fp32 is fine
    assert not check(1.0, float("nan")).passed
    bad = check(1.0, 4.0, nan=True)
    assert bad.bad1 == pytest.approx(1.01) and not check(GATE_BF16_BAD1, 4.0, nan=True).passed
    risk = check(1.0, float("nan"), ref=float("nan"))  # a risk row: no ground-truth condition
    assert risk.passed
