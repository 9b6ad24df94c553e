"""--device auto on a CPU picks OpenVINO or onnxruntime by measuring this model here (issue 56,
point 3): the choice follows its own measurements, is cached per model and CPU (a foreign or broken
cache entry is measured again, never trusted), and says why; ``STEREORISK_AUTO_MEASURE=off`` keeps
the vendor rule. No timing is asserted: which backend wins is the machine's business."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from stereorisk.runtime import autopick
from stereorisk.runtime.devices import openvino_available


@pytest.fixture
def measured(tmp_path: Path, monkeypatch) -> Path:
    if not openvino_available():
        pytest.skip("OpenVINO is not installed")
    monkeypatch.setenv("STEREORISK_AUTO_MEASURE", "on")
    monkeypatch.setenv("STEREORISK_OPENVINO_CACHE", str(tmp_path / "cache"))
    if not autopick.measuring():
        pytest.skip("not an x86 CPU: auto keeps the vendor rule")
    return tmp_path / "cache" / "auto"


def test_the_rule_follows_the_measurements() -> None:
    assert autopick._pick(100.0, 200.0).device == "openvino"
    assert autopick._pick(200.0, 100.0).device == "cpu"
    assert autopick._pick(97.0, 100.0).device == "cpu"  # within 5 %: no second runtime for nothing
    assert "2.00x faster" in autopick._pick(100.0, 200.0).reason


@pytest.fixture(scope="module")
def tiny_onnx(tmp_path_factory) -> Path:
    """A tiny network's dynamic export (measured in milliseconds, where the shipped one takes seconds)."""
    from stereorisk import build_model
    from stereorisk.export.pipeline import ExportOptions, export_model

    out = tmp_path_factory.mktemp("auto") / "tiny"
    opts = ExportOptions(formats=("onnx",), out=out, height=64, width=64, dynamic=True, verify=False)
    return export_model(build_model("tiny"), opts, base=out).files[0]


def test_auto_measures_once_caches_and_says_why(measured: Path, tiny_onnx: Path) -> None:
    from stereorisk.runtime.exported import open_exported

    first = open_exported(tiny_onnx, device="auto", threads=2)
    files = list(measured.glob("*.json"))
    assert len(files) == 1 and "measured now" in first.auto_reason, first.auto_reason
    stored = json.loads(files[0].read_text())
    want = autopick._pick(stored["openvino_ms"], stored["cpu_ms"]).device
    assert stored["device"] == want
    assert ("OpenVINO" in first.provider) == (want == "openvino"), (first.provider, stored)
    again = open_exported(tiny_onnx, device="auto", threads=2)
    assert "cached measurement" in again.auto_reason and again.provider == first.provider
    for broken in ("not json", json.dumps({"device": "cpu", "openvino_ms": -1, "cpu_ms": 5}),
                   json.dumps({"device": "gpu", "openvino_ms": 1, "cpu_ms": 5}), "x" * 10_000):
        files[0].write_text(broken)
        assert autopick._cached(files[0]) is None, broken  # never trusted
    redo = open_exported(tiny_onnx, device="auto", threads=2)
    assert "measured now" in redo.auto_reason  # measured again and rewritten
    assert json.loads(files[0].read_text())["device"] in ("openvino", "cpu")


def test_measurement_off_keeps_the_vendor_rule(tmp_path: Path, monkeypatch) -> None:
    from stereorisk.runtime.exported import open_exported
    from stereorisk.runtime.predict import default_model

    monkeypatch.setenv("STEREORISK_AUTO_MEASURE", "off")
    monkeypatch.setenv("STEREORISK_OPENVINO_CACHE", str(tmp_path / "cache"))
    opened = open_exported(default_model("fp32"), device="auto", threads=2)
    assert opened.auto_reason == "" and not (tmp_path / "cache" / "auto").exists()
