"""Dataset loaders against the values written into fixture trees of each real layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stereorisk.data import ETH3D, KITTI2012, KITTI2015, DatasetLayoutError, Middlebury, SceneFlow
from stereorisk.io import read_kitti_disparity, read_pfm
from tests import fixtures

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti15-devkit-demo"


def test_kitti15_values_and_masks(tmp_path: Path) -> None:
    truth = fixtures.kitti15(tmp_path)
    ds = KITTI2015(tmp_path)
    assert len(ds) == 2
    for s in ds:
        t = truth[s["name"] + ".png"]
        np.testing.assert_array_equal(s["left"], t["left"])
        np.testing.assert_array_equal(s["right"], t["right"])
        np.testing.assert_array_equal(s["valid"], t["occ"] > 0)
        np.testing.assert_array_equal(s["disp"][s["valid"]], t["occ"][t["occ"] > 0])  # value / 256 exactly
        np.testing.assert_array_equal(s["noc"], t["noc"] > 0)
        np.testing.assert_array_equal(s["obj_map"], t["obj"])
    test = KITTI2015(tmp_path / "testing", split="testing")  # ROOT may point at testing/
    assert len(test) == 3 and "disp" not in test[0]


def test_kitti12_values(tmp_path: Path) -> None:
    truth = fixtures.kitti12(tmp_path)
    for s in KITTI2012(tmp_path):
        t = truth[s["name"] + ".png"]
        np.testing.assert_array_equal(s["left"], t["left"])
        np.testing.assert_array_equal(s["disp"][s["valid"]], t["occ"][t["occ"] > 0])
        np.testing.assert_array_equal(s["noc"], t["noc"] > 0)


@pytest.mark.parametrize("missing", ["training/image_3/000001_10.png", "training/obj_map/000000_10.png",
                                     "training/disp_noc_0/000000_10.png"])
def test_kitti15_half_complete_names_the_missing_file(tmp_path: Path, missing: str) -> None:
    fixtures.kitti15(tmp_path)
    (tmp_path / missing).unlink()
    with pytest.raises(DatasetLayoutError) as err:
        KITTI2015(tmp_path)
    msg = str(err.value)
    assert missing in msg and "expected ROOT/" in msg and "\n" not in msg


def test_missing_dataset_folder(tmp_path: Path) -> None:
    with pytest.raises(DatasetLayoutError, match="does not exist"):
        KITTI2012(tmp_path / "nope")
    with pytest.raises(DatasetLayoutError, match="no training/colored_0"):
        KITTI2012(tmp_path)


def test_sceneflow_splits_pfm_endianness_and_max_disp(tmp_path: Path) -> None:
    truth = fixtures.sceneflow(tmp_path)
    train = SceneFlow(tmp_path, "train")
    assert len(train) == 3  # FlyingThings3D TRAIN + Monkaa + Driving
    by_name = {s["name"]: s for s in train}
    monkaa = by_name["Monkaa_frames_cleanpass_a_rain_of_stones_x2_left_0000"]  # big-endian PFM
    np.testing.assert_array_equal(monkaa["disp"], truth["monkaa"]["disp"])
    np.testing.assert_array_equal(monkaa["valid"], truth["monkaa"]["disp"] < 192)
    test = SceneFlow(tmp_path, "test", pass_="finalpass", max_disp=100)
    assert len(test) == 1
    s = test[0]
    np.testing.assert_array_equal(s["left"], truth["things_test"]["left_final"])
    np.testing.assert_array_equal(s["disp"], truth["things_test"]["disp"])
    np.testing.assert_array_equal(s["valid"], truth["things_test"]["disp"] < 100)


def test_sceneflow_passes_clean_final_both(tmp_path: Path) -> None:
    truth = fixtures.sceneflow(tmp_path)
    t = truth["things_train"]
    for name, want in (("clean", [t["left"]]), ("cleanpass", [t["left"]]), ("final", [t["left_final"]]),
                       ("both", [t["left"], t["left_final"]])):
        ds = SceneFlow(tmp_path, "train", pass_=name, subsets=("FlyingThings3D",))
        assert len(ds) == len(want), name
        for s, w in zip(ds, want):
            np.testing.assert_array_equal(s["left"], w)
            np.testing.assert_array_equal(s["disp"], t["disp"])  # one disparity for both passes
    both = SceneFlow(tmp_path, "train", pass_="both")
    assert len(both) == 6 and len({s["name"] for s in both}) == 6  # names stay unique across passes
    with pytest.raises(ValueError, match="pass"):
        SceneFlow(tmp_path, "train", pass_="dirty")


def test_sceneflow_missing_disparity(tmp_path: Path) -> None:
    fixtures.sceneflow(tmp_path)
    (tmp_path / "Driving/disparity/15mm_focallength/scene_forwards/fast/left/0001.pfm").unlink()
    with pytest.raises(DatasetLayoutError, match="Driving/disparity/.*0001.pfm"):
        SceneFlow(tmp_path, "train")


def test_middlebury_inf_mask_and_ndisp(tmp_path: Path) -> None:
    truth = fixtures.middlebury(tmp_path, "H")
    ds = Middlebury(tmp_path, resolution="H")
    assert [s["name"] for s in ds] == ["Adirondack", "Jadeplant"]
    for s in ds:
        t = truth[s["name"]]
        np.testing.assert_array_equal(s["valid"], np.isfinite(t["disp"]))
        np.testing.assert_array_equal(s["disp"][s["valid"]], t["disp"][np.isfinite(t["disp"])])
        np.testing.assert_array_equal(s["noc"], (t["mask"] == 255) & np.isfinite(t["disp"]))
        assert s["ndisp"] == 73
    with pytest.raises(DatasetLayoutError, match="trainingQ"):
        Middlebury(tmp_path, resolution="Q")


def test_eth3d_grey_images_become_rgb(tmp_path: Path) -> None:
    truth = fixtures.eth3d(tmp_path)
    for s in ETH3D(tmp_path):
        t = truth[s["name"]]
        assert s["left"].shape == t["left"].shape + (3,)
        np.testing.assert_array_equal(s["left"][..., 1], t["left"])
        np.testing.assert_array_equal(s["valid"], np.isfinite(t["disp"]))
        np.testing.assert_array_equal(s["noc"], (t["mask"] == 255) & np.isfinite(t["disp"]))
    (tmp_path / "two_view_training_gt/electro_1l/mask0nocc.png").unlink()
    with pytest.raises(DatasetLayoutError, match="two_view_training_gt/electro_1l/mask0nocc.png"):
        ETH3D(tmp_path)


def test_pfm_both_endiannesses(tmp_path: Path) -> None:
    d = np.random.default_rng(0).normal(size=(7, 5)).astype(np.float32)
    for big in (False, True):
        fixtures.write_pfm(tmp_path / f"{big}.pfm", d, big_endian=big)
        np.testing.assert_array_equal(read_pfm(tmp_path / f"{big}.pfm"), d)


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared (KITTI devkit demo files) not present")
def test_real_kitti_png_decoding_matches_pillow() -> None:
    Image = pytest.importorskip("PIL.Image")
    disp, valid = read_kitti_disparity(SHARED / "disp_gt.png")
    raw = np.array(Image.open(SHARED / "disp_gt.png")).astype(np.int64)  # an independent decoder
    assert disp.shape == (375, 1242)
    np.testing.assert_array_equal(valid, raw > 0)
    np.testing.assert_array_equal(disp, (raw / 256.0).astype(np.float32))
    assert 0.2 < valid.mean() < 0.3  # the README: about 24 % of pixels have ground truth
