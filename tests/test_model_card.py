"""training/model_card.py: the shipped model's card is assembled from real `stereorisk eval` runs."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from tests import fixtures

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("model_card", ROOT / "training/model_card.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_card_rows_match_the_library_on_the_same_scenes(tmp_path: Path, capsys) -> None:
    from stereorisk import metrics
    from stereorisk.data import SyntheticStereo
    from stereorisk.sgbm import SGBM

    mc = _script()
    ckpt = fixtures.tiny_checkpoint(tmp_path / "tiny.pt")
    out = tmp_path / "card.json"
    mc.main(["--checkpoint", str(ckpt), "--out", str(out), "--scenes", "2", "--size", "64x128", "--cpu-hours", "1.5"])
    card = json.loads(out.read_text())
    rows = card["eval"]["rows"]
    assert list(rows) == ["risk", "risk-adaptive", "expectation", "sgbm"]
    assert card["training"] == {"cpu_hours": 1.5} and card["files"] == {"checkpoint": "tiny.pt"}
    assert "iterations" in rows["risk-adaptive"] and "confidence" in rows["risk"] and "confidence" not in rows["sgbm"]
    # The SGBM row, recomputed here through the library directly (not through the CLI).
    ds = SyntheticStereo(2, seed=mc.CARD_SEED, height=64, width=128, max_disp=192.0)
    sgbm, band_samples, pix = SGBM(), [], []
    for i in range(2):
        s = ds[i]
        pred = sgbm(s["left"], s["right"])
        band_samples.append({"pred": pred, "gt": s["disp"], "mask": s["valid"]})
        pix.append({"pred": pred, "gt": np.where(s["valid"], s["disp"], np.inf), "noc": s["noc"]})
    want_bands = metrics.by_disparity_band(band_samples)
    want = metrics.synthetic(pix)["metrics"]
    got = rows["sgbm"]
    assert got["metrics"]["all"]["EPE"] == pytest.approx(want["all"]["EPE"], rel=1e-6)
    assert got["metrics"]["noc"]["bad-3"] == pytest.approx(want["noc"]["bad-3"], rel=1e-6)
    assert set(got["bands"]) == set(want_bands)
    for b, m in want_bands.items():
        assert got["bands"][b]["EPE"] == pytest.approx(m["EPE"], rel=1e-6) and got["bands"][b]["pixels"] == m["pixels"]
    assert card["risk"]["held_out"]["mean_error_px"] == pytest.approx(rows["risk"]["confidence"]["mean_error_px"])
    assert rows["risk"]["command"].startswith("stereorisk eval synthetic --seed 2026 --limit 2 --size 64x128 --model ")
    table = capsys.readouterr().out
    assert all(r["label"] in table for r in rows.values()) and "by ground-truth disparity" in table
    with pytest.raises(SystemExit, match="exists already"):  # never replaces a card unasked
        mc.main(["--checkpoint", str(ckpt), "--out", str(out), "--scenes", "1", "--size", "64x128"])
