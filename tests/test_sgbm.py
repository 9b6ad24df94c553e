"""The OpenCV StereoSGBM baseline behind --model sgbm: known-disparity scenes, eval and infer end to end."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from stereorisk.cli.app import app
from stereorisk.data import SyntheticStereo
from stereorisk.io import write_image
from stereorisk.runtime.predict import Predictor
from stereorisk.runtime.sgbm import SGBM, fitted_range, num_disparities


def _shifted_pair(d: int, h: int = 96, w: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """A fronto-parallel textured plane at disparity ``d`` px: right(x) = left(x + d)."""
    rng = np.random.default_rng(1)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (h, w + d, 3)).astype(np.float32), (0, 0), 1.0)
    tex = np.clip((tex - tex.mean()) * 3 + 128, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(tex[:, :w]), np.ascontiguousarray(tex[:, d : d + w])


def test_num_disparities_fits_the_input() -> None:
    assert num_disparities(1242) == 192
    assert num_disparities(1242, max_disp=100) == 112  # rounded up to a multiple of 16
    assert num_disparities(200) == 160 and num_disparities(100) == 64 and num_disparities(48) == 16


def test_recovers_a_known_plane_and_fills_every_hole() -> None:
    left, right = _shifted_pair(24)
    pred = SGBM()(left, right)
    assert pred.shape == left.shape[:2] and pred.dtype == np.float32
    assert np.isfinite(pred).all() and (pred > 0).all()  # dense: holes and the left border filled
    err = np.abs(pred - 24.0)
    assert np.median(err) < 0.25 and (err < 1.0).mean() > 0.95
    assert np.abs(pred[:, :24] - 24.0).max() < 1.0  # unmatched left border: extrapolated from the row


def test_predictor_from_path_and_option_errors() -> None:
    sgbm = Predictor.from_path("sgbm")
    assert isinstance(sgbm, SGBM) and "StereoSGBM" in sgbm.info["provider"]
    for kw in ({"head": "expectation"}, {"iters": 3}, {"risk": True}):
        try:
            Predictor.from_path("sgbm", **kw)
        except ValueError as exc:
            assert "sgbm" in str(exc)
        else:
            raise AssertionError(f"{kw} accepted for sgbm")


def test_eval_synthetic_scores_sgbm_as_a_hand_computed_metric(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    r = CliRunner().invoke(app, ["eval", "synthetic", "--model", "sgbm", "--limit", "2", "--size", "64x128",
                                 "--json", str(out)])
    assert r.exit_code == 0, r.output
    got = json.loads(out.read_text())
    assert got["settings"]["model"] == "sgbm"
    ds = SyntheticStereo(2, seed=2026, height=64, width=128, max_disp=192.0)
    err, n = 0.0, 0
    own_err, own_bad, own_n, scored = 0.0, 0, 0, 0  # SGBM's raw matches, straight from OpenCV
    for s in ds:
        pred = SGBM()(s["left"], s["right"])
        m = s["noc"] & s["valid"]
        err += float(np.abs(pred - s["disp"])[m].sum())
        n += int(m.sum())
        raw = SGBM().matcher(128, fitted_range(s["left"], s["right"])[0]).compute(s["left"], s["right"]).astype(np.float32) / 16.0
        has = s["valid"] & (s["disp"] > 0)
        hit = has & (raw > 0)
        e = np.abs(raw - s["disp"])[hit]
        own_err, own_bad, own_n, scored = own_err + float(e.sum()), own_bad + int((e > 3).sum()), own_n + int(hit.sum()), scored + int(has.sum())
    assert abs(got["metrics"]["noc"]["EPE"] - err / n) < 1e-4
    own = got["own_matches"]
    assert 0 < own_n < scored and own["pixels"] == own_n
    assert own["density"] == pytest.approx(100 * own_n / scored) and own["EPE"] == pytest.approx(own_err / own_n, rel=1e-5)
    assert own["bad-3"] == pytest.approx(100 * own_bad / own_n)
    assert "its own matches before hole filling" in r.output


def test_infer_writes_what_sgbm_computes(tmp_path: Path) -> None:
    left, right = _shifted_pair(16, 64, 160)
    write_image(tmp_path / "l.png", left)
    write_image(tmp_path / "r.png", right)
    r = CliRunner().invoke(app, ["infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "sgbm",
                                 "--out", str(tmp_path / "out"), "--format", "png16"])
    assert r.exit_code == 0, r.output
    raw = cv2.imread(str(tmp_path / "out" / "l_disp.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    np.testing.assert_allclose(raw / 256.0, SGBM()(left, right), atol=0.5 / 256 + 1e-6)
    bad = CliRunner().invoke(app, ["infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "sgbm",
                                   "--out", str(tmp_path / "out2"), "--format", "risk"])
    assert bad.exit_code == 1 and "sgbm" in str(bad.exception)  # UserError: main() prints it as one line


def test_the_range_is_fitted_to_the_pair_and_printed(tmp_path: Path) -> None:
    """A plane at 24 px: SGBM searches the 99th-percentile match (24 px) x 1.15 + 8 px rounded up to
    16 (48 px), not 192; --sgbm-range fixes the range; infer says which it used."""
    left, right = _shifted_pair(24, 120, 320)
    fit, n = fitted_range(left, right)
    assert n >= 20 and fit == pytest.approx(24 * 1.15 + 8, abs=1.0)
    sgbm = SGBM()
    assert np.median(np.abs(sgbm(left, right) - 24)) < 0.25 and sgbm.ranges == [48]
    fixed = SGBM(max_disp=100)
    fixed(left, right)
    assert fixed.ranges == [112]
    flat = np.full((120, 320, 3), 90, np.uint8)  # no feature to match: the model range
    assert fitted_range(flat, flat) == (192.0, 0)
    write_image(tmp_path / "l.png", left)
    write_image(tmp_path / "r.png", right)
    for extra, words in (([], "searched 0-48 px (fitted"), (["--sgbm-range", "64"], "searched 0-64 px (--sgbm-range 64)")):
        r = CliRunner().invoke(app, ["infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "sgbm",
                                     "--out", str(tmp_path / f"o{len(extra)}"), "--format", "png16", *extra])
        assert r.exit_code == 0 and words in r.output, r.output
    r = CliRunner().invoke(app, ["infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--sgbm-range", "64",
                                 "--out", str(tmp_path / "o9")])
    assert r.exit_code == 1 and "`model` sgbm" in str(r.exception)
