"""``calibrate``'s views (issue 54 point 4, issue 53 class 6): paired as cameras and OpenCV's samples
name them, checked from their headers before anything is decoded, decoded one pair at a time."""

from __future__ import annotations

import gc
import weakref
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereorisk.pairs import PairError
from stereorisk.camera.rig import RigError, calibrate_rig, parse_board
from stereorisk.camera.views import CalibrationViews, calibration_views, check_view_memory, pair_views

from . import rig_views
from .test_bad_inputs import run_cli


def _touch(folder: Path, names: list[str], size=(24, 32)) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        (folder / n).parent.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(folder / n), np.zeros(size, np.uint8))


@pytest.mark.parametrize(("lefts", "rights", "globs", "how"), [
    ([f"left{i:02d}.jpg" for i in range(1, 4)], [f"right{i:02d}.jpg" for i in range(1, 4)], ("left*.jpg", "right*.jpg"),
     "'left' / 'right' removed"),  # OpenCV's samples/data
    ([f"img_l_{i}.png" for i in range(3)], [f"img_r_{i}.png" for i in range(3)], ("img_l_*", "img_r_*"), "'l' / 'r' removed"),
    ([f"cam_0_{i:03d}.png" for i in range(3)], [f"cam_1_{i:03d}.png" for i in range(3)], ("cam_0_*", "cam_1_*"), "'0' / '1' removed"),
])
def test_one_folder_of_both_cameras_pairs_by_name_without_the_side_word(tmp_path: Path, lefts, rights, globs, how) -> None:
    _touch(tmp_path, lefts + rights)
    pairs, pairing = pair_views(str(tmp_path / globs[0]), str(tmp_path / globs[1]))
    assert how in pairing, pairing
    # the pairs an independent rule gives: the i-th file of each sorted list
    assert [(p.left.name, p.right.name) for p in pairs] == list(zip(sorted(lefts), sorted(rights)))


def test_names_without_a_side_word_pair_in_sorted_order_and_say_so(tmp_path: Path) -> None:
    _touch(tmp_path / "a", ["x1.png", "x2.png"])
    _touch(tmp_path / "b", ["y7.png", "y9.png"])
    pairs, pairing = pair_views(str(tmp_path / "a"), str(tmp_path / "b"))
    assert "sorted order" in pairing and [(p.left.name, p.right.name) for p in pairs] == [("x1.png", "y7.png"), ("x2.png", "y9.png")]
    _touch(tmp_path / "b", ["y8.png"])
    with pytest.raises(PairError, match="2 left and 3 right views pair neither"):
        pair_views(str(tmp_path / "a"), str(tmp_path / "b"))


def test_sizes_and_memory_are_checked_from_the_headers_before_decoding(tmp_path: Path) -> None:
    _touch(tmp_path / "left", ["a.png"])
    _touch(tmp_path / "right", ["a.png"])
    png = cv2.imencode(".png", np.zeros((40, 60), np.uint8))[1].tobytes()
    for side in ("left", "right"):  # a header that says 60x40, and no pixels after it
        (tmp_path / side / "b.png").write_bytes(png[:40])
    with pytest.raises(RigError, match="b.png: 60x40 px, the first pair 32x24"):
        calibration_views(str(tmp_path / "left"), str(tmp_path / "right"))
    with pytest.raises(RigError, match=r"a 6000x4000 view pair needs about 0\.4 GB .* 0\.1 GB is free: downscale"):
        check_view_memory(4000, 6000, free_bytes=100_000_000)
    check_view_memory(4000, 6000, free_bytes=1_000_000_000)


def test_calibration_holds_one_pair_at_a_time() -> None:
    rig = rig_views.known_rig()
    rendered = rig_views.board_views(rig, 6)
    alive: set[int] = set()
    peak = [0]

    def read():
        for name, left, right in rendered:
            views = (left.copy(), right.copy())
            for v in views:
                alive.add(id(v))
                weakref.finalize(v, alive.discard, id(v))
            peak[0] = max(peak[0], len(alive))
            yield name, *views
            del views
            gc.collect()

    views = CalibrationViews(len(rendered), "by name", tuple((n, n) for n, _, _ in rendered), read)
    result = calibrate_rig(views, parse_board("9x6", 0.03, "chessboard", None, "DICT_5X5_100"))
    assert peak[0] <= 4  # this pair and the one before it at most, never all 12 images
    assert result.K1[0, 0] == pytest.approx(rig.K1[0, 0], rel=0.01)


def test_calibrate_on_opencv_sample_naming_lists_the_pairs_and_both_next_steps(tmp_path: Path, monkeypatch, capsys) -> None:
    rig = rig_views.known_rig()
    for i, (_, left, right) in enumerate(rig_views.board_views(rig, 6), start=1):
        assert cv2.imwrite(str(tmp_path / f"left{i:02d}.png"), left) and cv2.imwrite(str(tmp_path / f"right{i:02d}.png"), right)
    out = tmp_path / "rig.yaml"
    rc, text, err = run_cli(monkeypatch, capsys, "calibrate", str(tmp_path / "left*.png"), str(tmp_path / "right*.png"),
                            "--square", "0.03", "--out", str(out))
    assert rc == 0, text + err
    assert "6 pair(s), paired by name with 'left' / 'right' removed: left01.png + right01.png" in text
    flat = " ".join(text.split())  # the console wraps long lines
    assert f"--rectify {out}" in flat and f"--calib {out}" in flat
    assert out.is_file()
