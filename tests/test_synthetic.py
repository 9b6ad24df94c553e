"""The procedural generator: reproducibility, ranges, and exact geometry of the two views."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import stereorisk.data.synthetic as syn
from stereorisk.data import SyntheticConfig, SyntheticStereo


def test_reproducible_by_seed_and_index() -> None:
    a, b = SyntheticStereo(10, seed=7, height=64, width=96), SyntheticStereo(10, seed=7, height=64, width=96)
    for key in ("left", "right", "disp", "noc"):
        np.testing.assert_array_equal(a[3][key], b[3][key])
    assert not np.array_equal(a[3]["left"], a[4]["left"])
    assert not np.array_equal(a[3]["disp"], SyntheticStereo(10, seed=8, height=64, width=96)[3]["disp"])
    np.testing.assert_array_equal(a[13]["disp"], a[3]["disp"])  # indices wrap modulo length


def test_shapes_dtypes_and_disparity_range() -> None:
    ds = SyntheticStereo(5, seed=1, height=96, width=160, min_disp=2.0, max_disp=40.0)
    for s in ds:
        assert s["left"].shape == (96, 160, 3) and s["left"].dtype == np.uint8
        assert s["disp"].dtype == np.float32
        assert s["disp"].min() >= 2.0 - 1e-4 and s["disp"].max() < 40.0
        assert s["valid"].all() and (s["noc"] <= s["valid"]).all()
        assert 0.3 < s["noc"].mean() < 1.0


def _linear_textures(monkeypatch) -> None:
    """Textures linear in x and y: bilinear resampling reproduces them exactly."""

    def linear(rng, h, w):
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        g = rng.uniform(-0.3, 0.3, (2, 3)).astype(np.float32)
        base = rng.uniform(60, 200, 3).astype(np.float32)
        return np.clip(base + xx[..., None] * g[0] * 0.2 + yy[..., None] * g[1], 0, 255)

    monkeypatch.setattr(syn, "_texture", linear)


def test_right_view_is_the_exact_warp_at_non_occluded_pixels(monkeypatch) -> None:
    """Sampling the right image at x - d(x) reproduces the left wherever the left point is visible."""
    _linear_textures(monkeypatch)
    cfg = SyntheticConfig(height=96, width=160, max_disp=40.0, noise=0.0, photometric=False)
    errs_noc, errs_occ = [], []
    for i in range(6):
        s = syn.render_scene(cfg, np.random.default_rng([3, i]))
        h, w = s["disp"].shape
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        warped = cv2.remap(s["right"].astype(np.float32), xs - s["disp"], ys, cv2.INTER_LINEAR)
        err = np.abs(warped - s["left"].astype(np.float32)).max(-1)
        # Keep pixels whose two right-view neighbours both see the same surface (bilinear is then
        # exact up to uint8 rounding): no occlusion edge within 2 px.
        noc = cv2.erode(s["noc"].astype(np.uint8), np.ones((1, 5), np.uint8)).astype(bool)
        edge = cv2.dilate((cv2.Laplacian(s["disp"], cv2.CV_32F) != 0).astype(np.uint8), np.ones((3, 5), np.uint8))
        keep = noc & ~edge.astype(bool) & (xs - s["disp"] > 1)
        errs_noc.append(err[keep])
        errs_occ.append(err[~s["noc"] & (xs - s["disp"] > 1)])
    noc_err, occ_err = np.concatenate(errs_noc), np.concatenate(errs_occ)
    assert noc_err.size > 10_000
    assert np.percentile(noc_err, 99) <= 1.0  # uint8 rounding of each view
    assert occ_err.size > 100 and np.median(occ_err) > 5  # occluded points really differ


def test_generator_speed_is_measurable() -> None:
    """Not a timing assertion: the generator runs at training crop size and produces varied scenes."""
    ds = SyntheticStereo(4, seed=0, height=256, width=512)
    stds = [float(ds[i]["disp"].std()) for i in range(4)]
    assert all(v > 0.5 for v in stds)


def test_bad_config() -> None:
    with pytest.raises(ValueError, match="min_disp"):
        SyntheticConfig(min_disp=10, max_disp=5)


def test_cli_writes_pairs_that_decode_to_the_generator_output(tmp_path) -> None:
    from typer.testing import CliRunner

    from stereorisk.cli.app import app
    from stereorisk.io import read_image, read_kitti_disparity, read_pfm

    args = ["synthetic", "--out", str(tmp_path), "--count", "2", "--seed", "5", "--size", "64x96"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    s = SyntheticStereo(2, seed=5, height=64, width=96)[1]
    np.testing.assert_array_equal(read_image(tmp_path / "left" / "0005_000001.png"), s["left"])
    np.testing.assert_array_equal(read_image(tmp_path / "right" / "0005_000001.png"), s["right"])
    np.testing.assert_array_equal(read_pfm(tmp_path / "disp" / "0005_000001.pfm"), s["disp"])
    d16, _ = read_kitti_disparity(tmp_path / "disp" / "0005_000001.png")
    assert np.abs(d16 - s["disp"]).max() <= 0.5 / 256 + 1e-6
    again = CliRunner().invoke(app, args)
    assert again.exit_code != 0 and "--force" in str(again.exception or again.output)
