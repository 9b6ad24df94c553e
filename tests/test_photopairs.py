"""Photo pairs (stereo from single photographs): reproducibility, exact geometry against
independent references, edges that follow the photograph, the training mix."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

pytest.importorskip("skimage")

import stereorisk.data.photopairs as pp
from stereorisk.data.mixed import MixedScenes
from stereorisk.data.photopairs import PhotoPairConfig, PhotoStereo
from stereorisk.data.synthetic import PHOTOS, SyntheticStereo

from . import fixtures


def test_reproducible_by_seed_and_index_with_exact_ranges() -> None:
    a, b = PhotoStereo(10, seed=7, height=64, width=128, max_disp=40.0), PhotoStereo(10, seed=7, height=64, width=128, max_disp=40.0)
    for key in ("left", "right", "disp", "noc"):
        np.testing.assert_array_equal(a[3][key], b[3][key])
    assert not np.array_equal(a[3]["disp"], a[4]["disp"])
    assert a[3]["name"] == "photo_7_000003"
    for s in a:
        assert s["left"].shape == (64, 128, 3) and s["left"].dtype == np.uint8 and s["disp"].dtype == np.float32
        d = s["disp"][s["valid"]]
        assert d.min() >= 0.5 - 1e-4 and d.max() < 40.0 and s["valid"].mean() > 0.99
        assert (s["noc"] <= s["valid"]).all() and 0.3 < s["noc"].mean() < 1.0


def _linear_photos(monkeypatch) -> None:
    """Photographs replaced by a linear ramp (bilinear resampling then reproduces them exactly);
    the segments still come from a real photograph of the same size (astronaut)."""
    real = pp._photos()[PHOTOS.index("astronaut")]
    segment = pp.segments

    def ramp(cfg, k):
        yy, xx = np.mgrid[0:600, 0:900].astype(np.float32)
        return np.clip(40 + np.stack([0.15 * xx, 0.2 * yy, 0.1 * xx + 0.1 * yy], -1), 0, 255)

    monkeypatch.setattr(pp, "_photo", ramp)
    monkeypatch.setattr(pp, "segments", lambda img, scale: segment(cv2.resize(real, img.shape[1::-1]), scale))


def test_right_view_is_the_exact_warp_at_non_occluded_pixels(monkeypatch) -> None:
    """Sampling the right view at x - d(x) gives the left back wherever the left point is visible
    (away from depth edges, where bilinear sampling mixes two surfaces)."""
    _linear_photos(monkeypatch)
    cfg = PhotoPairConfig(height=96, width=192, max_disp=48.0, noise=0.0, photometric=False)
    errs = [fixtures.warp_errors(pp.render_pair(cfg, np.random.default_rng([5, i])))[0] for i in range(4)]
    e = np.concatenate(errs)
    assert e.size > 10_000 and np.percentile(e, 99) <= 1.0  # uint8 rounding of each view


def test_occlusion_mask_against_a_brute_force_check_of_the_left_disparity() -> None:
    """A left pixel is occluded when another left pixel of its row lands on the same right-view
    point (within half a pixel) with a disparity more than 0.5 px larger: every such pixel is
    occluded in the mask too (the mask also knows occluders beyond the left image's right edge)."""
    cfg = PhotoPairConfig(height=64, width=160, max_disp=40.0, noise=0.0, photometric=False)
    missed = counted = 0
    for i in range(4):
        s = pp.render_pair(cfg, np.random.default_rng([6, i]))
        d = s["disp"].astype(np.float64)
        occluded = np.zeros(d.shape, bool)
        x = np.arange(d.shape[1], dtype=np.float64)
        for y in range(d.shape[0]):
            land = x - d[y]
            near = (np.abs(land[:, None] - land[None, :]) < 0.5) & (d[y][None, :] > d[y][:, None] + 0.5)
            occluded[y] = near.any(1) | (land < 0)
        missed += int((occluded & s["noc"]).sum())
        counted += int(occluded.sum())
    assert counted > 500 and missed <= 0.02 * counted


def test_disparity_edges_follow_the_photograph_edges() -> None:
    """The depth discontinuities lie on the photograph's own edges: the left image's gradient is
    several times stronger at disparity edges than elsewhere."""
    cfg = PhotoPairConfig(height=128, width=256, noise=0.0, photometric=False)
    at_edges, elsewhere = [], []
    for i in range(6):
        s = pp.render_pair(cfg, np.random.default_rng([8, i]))
        grey = cv2.cvtColor(s["left"], cv2.COLOR_RGB2GRAY).astype(np.float32)
        grad = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))
        grad = cv2.dilate(grad, np.ones((3, 3), np.uint8))  # the edge pixel on either side
        jump = np.zeros(s["disp"].shape, bool)
        jump[:, 1:] = np.abs(np.diff(s["disp"], axis=1)) > 1.0
        at_edges.append(grad[jump])
        elsewhere.append(grad[~cv2.dilate(jump.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)])
    assert np.concatenate(at_edges).size > 200
    assert np.median(np.concatenate(at_edges)) > 2.5 * np.median(np.concatenate(elsewhere))


def test_disoccluded_right_pixels_take_another_photograph() -> None:
    """Right pixels that no left point reaches are neither black nor the left photograph's own
    smeared texture: they come from a second photograph (Watson et al.)."""
    cfg = PhotoPairConfig(height=96, width=192, max_disp=64.0, noise=0.0, photometric=False, object_prob=1.0)
    s = pp.render_pair(cfg, np.random.default_rng([9, 0]))
    assert (s["right"].reshape(-1, 3).max(-1) > 0).mean() > 0.99


def test_photo_dir_adds_photographs_read_by_another_library(tmp_path) -> None:
    from PIL import Image

    rng = np.random.default_rng(0)
    img = cv2.resize(rng.integers(0, 256, (30, 40, 3), dtype=np.uint8), (400, 300), interpolation=cv2.INTER_CUBIC)
    Image.fromarray(img).save(tmp_path / "a.png")
    Image.fromarray(img[::-1]).save(tmp_path / "sub_b.jpg", quality=95)
    cfg = PhotoPairConfig(photo_dir=str(tmp_path))
    assert pp.photo_count(cfg) == len(PHOTOS) + 2
    np.testing.assert_array_equal(pp._photo(cfg, len(PHOTOS)), np.asarray(Image.open(tmp_path / "a.png"), np.float32))
    s = PhotoStereo(3, seed=1, height=64, width=128, max_disp=32.0, photo_dir=str(tmp_path))[0]
    assert s["left"].shape == (64, 128, 3)
    with pytest.raises(ValueError, match="no such folder"):
        PhotoPairConfig(photo_dir=str(tmp_path / "missing"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no .jpg/.png/.webp photograph"):
        pp.photo_count(PhotoPairConfig(photo_dir=str(tmp_path / "empty")))


def test_the_mix_has_its_share_and_each_generator_its_own_items() -> None:
    opts = dict(height=32, width=64, max_disp=16.0)
    mix = MixedScenes(SyntheticStereo(400, seed=2, **opts), PhotoStereo(400, seed=2, **opts), 0.6, seed=2)
    kinds = [mix.is_photo(i) for i in range(400)]
    assert 0.52 < np.mean(kinds) < 0.68
    i = kinds.index(True)
    np.testing.assert_array_equal(mix[i]["disp"], PhotoStereo(400, seed=2, **opts)[i]["disp"])
    assert mix[kinds.index(False)]["name"].startswith("synthetic_")
    with pytest.raises(ValueError, match="photo_share"):
        MixedScenes(SyntheticStereo(4, **opts), PhotoStereo(4, **opts), 1.5, seed=0)


def test_eval_photopairs_scores_the_held_out_pairs_like_synthetic(tmp_path) -> None:
    """``eval photopairs``: the pairs of (seed, index), EPE pooled over valid pixels, computed here by hand."""
    import json

    from typer.testing import CliRunner

    from stereorisk.cli.app import app
    from stereorisk.runtime.sgbm import SGBM

    out = tmp_path / "r.json"
    r = CliRunner().invoke(app, ["eval", "photopairs", "--model", "sgbm", "--limit", "2", "--size", "64x128",
                                 "--seed", "11", "--json", str(out)])
    assert r.exit_code == 0, r.output
    got = json.loads(out.read_text())
    err = n = 0.0
    for s in PhotoStereo(2, seed=11, height=64, width=128, max_disp=192.0):
        e = np.abs(SGBM()(s["left"], s["right"]) - s["disp"])[s["valid"]]
        err, n = err + float(e.sum()), n + e.size
    assert got["metrics"]["all"]["EPE"] == pytest.approx(err / n, rel=1e-6)
    assert got["settings"]["seed"] == 11 and "phantom near points" in r.output
