"""The procedural generator: reproducibility, ranges, and exact geometry of the two views."""

from __future__ import annotations

import numpy as np
import pytest

import stereorisk.data.synthetic as syn
from stereorisk.data import SyntheticConfig, SyntheticStereo

from . import fixtures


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
        d = s["disp"][s["valid"]]
        assert d.min() >= 2.0 - 1e-4 and d.max() < 40.0
        assert s["valid"].mean() > 0.99 and (s["noc"] <= s["valid"]).all()
        assert 0.3 < s["noc"].mean() < 1.0


def _linear_textures(monkeypatch) -> None:
    """Textures linear in x and y: bilinear resampling reproduces them exactly."""

    def linear(rng, h, w, *_):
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
        visible, occluded = fixtures.warp_errors(syn.render_scene(cfg, np.random.default_rng([3, i])))
        errs_noc.append(visible)
        errs_occ.append(occluded)
    noc_err, occ_err = np.concatenate(errs_noc), np.concatenate(errs_occ)
    assert noc_err.size > 10_000
    assert np.percentile(noc_err, 99) <= 1.0  # uint8 rounding of each view
    assert occ_err.size > 100 and np.median(occ_err) > 5  # occluded points really differ


def test_disparities_cover_the_full_range_with_a_depth_like_distribution() -> None:
    """Default 0-192 px: most pixels below ~100 px, a few near surfaces above 150 px (issue 14)."""
    ds = SyntheticStereo(24, seed=11, height=128, width=256)
    d = np.concatenate([s["disp"][s["valid"]] for s in ds])
    assert (d < 100).mean() > 0.7
    assert (d > 150).mean() > 0.005 and d.max() > 170 and d.max() < 192
    assert (d < 32).mean() > 0.1  # far background and the ground's upper part


def test_ground_plane_grows_toward_the_bottom() -> None:
    """A scene with only background and ground: disparity rises linearly toward the last row."""
    cfg = SyntheticConfig(height=96, width=160, ground_prob=1.0, wall_prob=0.0, min_layers=0, max_layers=0,
                          max_thin=0)
    rising = 0
    for i in range(6):
        rng = np.random.default_rng([4, i])
        s = syn.render_scene(cfg, rng)
        bottom = s["disp"][-12:]
        # Where the ground wins, disparity is linear in y: second differences along the column vanish
        # (in most columns: a rolled horizon may cross the last rows at one side).
        linear = np.abs(np.diff(bottom, n=2, axis=0)).max(axis=0) < 1e-3
        assert linear.mean() > 0.9
        rising += np.median(s["disp"][-1]) > np.median(s["disp"][0]) + 5
    assert rising == 6


def test_photographs_are_bundled_and_exclude_the_real_stereo_pair() -> None:
    skimage_data = pytest.importorskip("skimage.data")
    photos = syn._photos()
    assert len(photos) == len(syn.PHOTOS) >= 10
    assert all(p.ndim == 3 and p.shape[2] == 3 and p.dtype == np.float32 and p.std() > 5 for p in photos)
    for real in skimage_data.stereo_motorcycle()[:2]:  # kept for independent evaluation only
        assert all(p.shape != real.shape or not np.array_equal(p, real) for p in photos)
    assert not any("motorcycle" in n for n in syn.PHOTOS)
    # A photo texture carries a photograph's broad, natural spectrum: neither flat nor white noise.
    rng = np.random.default_rng(0)
    tex = syn._photo(rng, 96, 160)
    assert tex.shape == (96, 160, 3) and np.isfinite(tex).all()


def test_procedural_only_scenes_need_no_photographs(monkeypatch) -> None:
    def no_photos():
        raise AssertionError("photographs loaded although photos=False")

    monkeypatch.setattr(syn, "_photos", no_photos)
    s = SyntheticStereo(3, seed=2, height=64, width=96, photos=False)
    assert s[0]["left"].shape == (64, 96, 3)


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
    name = "synthetic_5_000001"  # the name eval synthetic --seed 5 gives this pair: its maps score
    assert s["name"] == name
    np.testing.assert_array_equal(read_image(tmp_path / "left" / f"{name}.png"), s["left"])
    np.testing.assert_array_equal(read_image(tmp_path / "right" / f"{name}.png"), s["right"])
    np.testing.assert_array_equal(read_pfm(tmp_path / "disp" / f"{name}.pfm"), s["disp"])
    d16, _ = read_kitti_disparity(tmp_path / "disp" / f"{name}.png")
    assert np.abs(d16 - s["disp"]).max() <= 0.5 / 256 + 1e-6
    again = CliRunner().invoke(app, args)
    assert again.exit_code != 0 and "--force" in str(again.exception or again.output)
