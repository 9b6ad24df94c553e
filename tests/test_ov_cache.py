"""OpenVINO starts warm (issue 56, point 3): a second runner of the same model and size loads the
compiled model from the disk cache and computes the same maps; a changed, foreign or unsafe cache
entry is never used (rebuilt, or the cache skipped)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("openvino")

from stereorisk.runtime import ov_cache
from stereorisk.runtime.ov_backend import openvino_core, openvino_model
from stereorisk.runtime.predict import DEFAULT_MODEL

pytestmark = pytest.mark.skipif(openvino_core() is None, reason="OpenVINO sees no CPU here")
SHAPE = (1, 3, 256, 256)


def _run(data: bytes):
    runner, _, names = openvino_model(data, "fp32", threads=1)
    rng = np.random.default_rng(0)
    left = rng.uniform(0, 255, SHAPE).astype(np.float32)
    right = np.roll(left, -5, axis=3)
    return runner(left, right, ("disparity",))["disparity"], runner.from_cache


def test_a_second_run_loads_the_compiled_model_and_computes_the_same(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("STEREORISK_OPENVINO_CACHE", str(tmp_path / "cache"))
    data = Path(DEFAULT_MODEL).read_bytes()
    first, cached = _run(data)
    assert not cached
    folder = ov_cache.cache_folder(ov_cache.model_digest(data), "CPU", "fp32", SHAPE)
    blobs = sorted(p.name for p in folder.iterdir() if p.suffix == ".blob")
    assert blobs and json.loads((folder / ov_cache.DIGESTS).read_text()).keys() == set(blobs)
    assert folder.stat().st_mode & 0o777 == 0o700
    second, cached = _run(data)
    assert cached and np.array_equal(first, second)

    # a byte changed inside the blob (OpenVINO alone would load it): rebuilt, the same maps
    blob = folder / blobs[0]
    raw = bytearray(blob.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    blob.write_bytes(bytes(raw))
    third, cached = _run(data)
    assert not cached and np.array_equal(first, third)
    assert json.loads((folder / ov_cache.DIGESTS).read_text())[blobs[0]] == ov_cache._digest(blob)

    # a folder others may write to is not used at all
    os.chmod(folder, 0o777)
    fourth, cached = _run(data)
    assert not cached and np.array_equal(first, fourth)


def test_the_cache_can_be_turned_off(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("STEREORISK_OPENVINO_CACHE", "off")
    assert ov_cache.cache_root() is None and ov_cache.cache_folder(ov_cache.model_digest(b"x"), "CPU", "fp32", SHAPE) is None
    monkeypatch.setenv("STEREORISK_OPENVINO_CACHE", "")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert ov_cache.cache_root() == tmp_path / "stereorisk" / "openvino"
