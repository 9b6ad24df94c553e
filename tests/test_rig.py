"""``stereorisk calibrate``: chessboard views rendered from a known rig (tests/rig_views.py) are
calibrated back to it, checked against the rig itself (its focal lengths and baseline, and its true
corners projected with ``cv2.projectPoints`` then rectified with the written file, decoded by
``cv2.FileStorage``); an outlier view is named and left out; bad requests are one line."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from stereorisk.camera.calibration import read_calibration

from . import rig_views
from .test_bad_inputs import run_cli


@pytest.fixture(scope="module")
def views(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("rig")
    rig = rig_views.known_rig()
    pairs = rig_views.board_views(rig, 12)
    # one view whose right image slipped 6 px (a rolling-shutter or sync fault): an outlier in stereo
    name, left, right = pairs[5]
    pairs[5] = (name, left, np.roll(right, 6, axis=0))
    for name, left, right in pairs:
        for side, img in (("left", left), ("right", right)):
            (root / side).mkdir(exist_ok=True)
            assert cv2.imwrite(str(root / side / name), img)
    return {"root": root, "rig": rig, "pairs": pairs}


def _matrices(path: Path) -> dict[str, np.ndarray]:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        return {k: fs.getNode(k).mat() for k in ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q")}
    finally:
        fs.release()


def test_a_rendered_rig_is_calibrated_back(views, monkeypatch, capsys) -> None:
    root, rig = views["root"], views["rig"]
    out = root / "rig.yaml"
    rc, text, err = run_cli(monkeypatch, capsys, "calibrate", str(root / "left"), str(root / "right"), "--board", "9x6",
                            "--square", "0.03", "--out", str(out))
    assert rc == 0, text + err
    assert "left out: view05.png" in text and "RMS reprojection error" in text and f"wrote {out}" in text, text
    m = _matrices(out)
    assert m["K1"][0, 0] == pytest.approx(rig.K1[0, 0], rel=0.005) and m["K2"][1, 1] == pytest.approx(rig.K2[1, 1], rel=0.005)
    assert np.linalg.norm(m["T"]) == pytest.approx(np.linalg.norm(rig.T), rel=0.01)
    # the rig's true corners (no detection involved), rectified with the file: on one row in both views
    rng = np.random.default_rng(5)
    pts = np.column_stack([rng.uniform(-0.3, 0.4, 200), rng.uniform(-0.2, 0.2, 200), rng.uniform(0.5, 2.0, 200)])
    a = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), rig.K1, rig.D1)[0].reshape(-1, 2)
    b = cv2.projectPoints(pts, cv2.Rodrigues(rig.R)[0], rig.T, rig.K2, rig.D2)[0].reshape(-1, 2)
    inside = np.all([(p[:, 0] >= 0) & (p[:, 0] < rig_views.W) & (p[:, 1] >= 0) & (p[:, 1] < rig_views.H) for p in (a, b)], axis=0)
    ya = cv2.undistortPoints(a[inside, None], m["K1"], m["D1"], R=m["R1"], P=m["P1"])[:, 0]
    yb = cv2.undistortPoints(b[inside, None], m["K2"], m["D2"], R=m["R2"], P=m["P2"])[:, 0]
    assert inside.sum() > 100 and np.median(np.abs(ya[:, 1] - yb[:, 1])) < 0.2
    # and their rectified disparity gives their depth through the file's Q, as --calib reads it
    calib = read_calibration(out)
    depth = calib.depth((ya[:, 0] - yb[:, 0]).astype(np.float32))
    assert np.median(np.abs(depth / pts[inside, 2] - 1)) < 0.01
    assert calib.size == (rig_views.W, rig_views.H)


def test_what_cannot_be_calibrated_is_one_line(views, tmp_path, monkeypatch, capsys) -> None:
    root = views["root"]
    rng = np.random.default_rng(1)
    for side in ("left", "right"):
        (tmp_path / "noise" / side).mkdir(parents=True)
        for k in range(6):
            assert cv2.imwrite(str(tmp_path / "noise" / side / f"{k}.png"), rng.integers(0, 256, (120, 160), dtype=np.uint8))
    (tmp_path / "sizes" / "left").mkdir(parents=True)
    (tmp_path / "sizes" / "right").mkdir(parents=True)
    for k, (name, left, right) in enumerate(views["pairs"][:6]):
        assert cv2.imwrite(str(tmp_path / "sizes" / "left" / name), left if k else left[:, :400])
        assert cv2.imwrite(str(tmp_path / "sizes" / "right" / name), right if k else right[:, :400])
    (tmp_path / "taken.yaml").write_text("keep me\n")
    sides = [str(root / "left"), str(root / "right")]
    for args, words in (
        ([str(tmp_path / "noise/left"), str(tmp_path / "noise/right"), "--square", "0.03"], "found in both views of 0 of 6"),
        ([*sides, "--square", "0"], "must be positive"),
        ([*sides, "--square", "25"], "give it in metres"),
        ([*sides, "--square", "0.03", "--board", "9by6"], "expected COLSxROWS"),
        ([*sides, "--square", "0.03", "--charuco"], "needs --marker"),
        ([str(tmp_path / "sizes/left"), str(tmp_path / "sizes/right"), "--square", "0.03"], "every view must come from"),
        ([*sides, "--square", "0.03", "--out", str(tmp_path / "taken.yaml")], "exists already"),
    ):
        if "--out" not in args:
            args = [*args, "--out", str(tmp_path / "new.yaml")]
        rc, out, err = run_cli(monkeypatch, capsys, "calibrate", *args)
        lines = [ln for ln in (out + err).splitlines() if ln.startswith("error")]
        assert rc == 1 and len(lines) == 1 and words in lines[0] and "Traceback" not in out + err, (args, out + err)
        assert not (tmp_path / "new.yaml").exists()
    assert (tmp_path / "taken.yaml").read_text() == "keep me\n"


def test_a_charuco_board_calibrates_the_same_rig(tmp_path, monkeypatch, capsys) -> None:
    rig = rig_views.known_rig()
    for name, left, right in rig_views.charuco_views(rig, 10):
        for side, img in (("left", left), ("right", right)):
            (tmp_path / side).mkdir(exist_ok=True)
            assert cv2.imwrite(str(tmp_path / side / name), img)
    out = tmp_path / "rig.yaml"
    rc, text, err = run_cli(monkeypatch, capsys, "calibrate", str(tmp_path / "left"), str(tmp_path / "right"), "--charuco",
                            "--board", "8x6", "--square", "0.03", "--marker", "0.022", "--out", str(out))
    assert rc == 0, text + err
    m = _matrices(out)
    assert m["K1"][0, 0] == pytest.approx(rig.K1[0, 0], rel=0.005) and m["K2"][0, 0] == pytest.approx(rig.K2[0, 0], rel=0.005)
    assert np.linalg.norm(m["T"]) == pytest.approx(np.linalg.norm(rig.T), rel=0.01)


def test_two_videos_calibrate_from_every_nth_frame(views, tmp_path, monkeypatch, capsys) -> None:
    pairs = [p for k, p in enumerate(views["pairs"]) if k != 5]  # the slipped view left out: MJPG frames, 2 per view
    for side in (1, 2):
        writer = cv2.VideoWriter(str(tmp_path / f"{side}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (rig_views.W, rig_views.H))
        for p in pairs:
            for _ in range(2):
                writer.write(cv2.cvtColor(p[side], cv2.COLOR_GRAY2BGR))
        writer.release()
    out = tmp_path / "rig.yaml"
    rc, text, err = run_cli(monkeypatch, capsys, "calibrate", str(tmp_path / "1.avi"), str(tmp_path / "2.avi"), "--every", "2",
                            "--square", "0.03", "--out", str(out))
    assert rc == 0 and f"{len(pairs)} of {len(pairs)} pairs kept" in text, text + err
    assert np.linalg.norm(_matrices(out)["T"]) == pytest.approx(np.linalg.norm(views["rig"].T), rel=0.01)


def test_infer_rectify_turns_raw_views_into_the_rectified_pair(tmp_path, monkeypatch, capsys) -> None:
    from stereorisk.camera.rig import Rectifier, write_rig
    from stereorisk.camera.rigfiles import read_rig

    rig = rig_views.known_rig()
    rect = rig_views.rectified_rig(rig)
    write_rig(tmp_path / "rig.yaml", rect)
    # a rectified scene of known disparity (a textured plane 12 px away), then what the raw cameras see of it
    d0 = 12
    left_rect, right_rect, raw_l, raw_r = rig_views.raw_plane(rect, d0)
    for name, img in (("l.png", raw_l), ("r.png", raw_r)):
        assert cv2.imwrite(str(tmp_path / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    # rectifying the raw views gives the rectified pair back (inside: away from the borders the raw views miss)
    back = Rectifier(read_rig(tmp_path / "rig.yaml"))(raw_l, raw_r)
    inner = np.s_[40:-40, 50:-50]
    for got, want in zip(back, (left_rect, right_rect)):
        assert np.abs(got[inner].astype(float) - want[inner]).mean() < 2.5  # 1.3 measured; 7.6 one row off
    args = [str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "sgbm", "--sgbm-range", "32", "--format", "pfm,depth"]
    rc, text, err = run_cli(monkeypatch, capsys, "infer", *args, "--rectify", str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "o"))
    assert rc == 0 and "rectified left view's frame" in text and "calibration" in text, text + err
    disp = cv2.imread(str(tmp_path / "o" / "l_disp.pfm"), cv2.IMREAD_UNCHANGED)[inner]
    assert np.mean(np.abs(disp - d0) < 0.5) > 0.9, np.median(disp)
    depth = cv2.imread(str(tmp_path / "o" / "l_depth.pfm"), cv2.IMREAD_UNCHANGED)[inner]
    want = rect.P1[0, 0] * np.linalg.norm(rig.T) / d0  # Z = f B / d of the rectified views
    assert np.nanmedian(depth) == pytest.approx(want, rel=0.01)
    assert "rectified" in (tmp_path / "o" / "RECTIFIED.txt").read_text()
    # the raw views themselves: vertical offsets and distortion leave most pixels wrong
    rc, text, err = run_cli(monkeypatch, capsys, "infer", *args[:-2], "--format", "pfm", "--out", str(tmp_path / "raw"))
    raw_disp = cv2.imread(str(tmp_path / "raw" / "l_disp.pfm"), cv2.IMREAD_UNCHANGED)[inner]
    assert rc == 0 and np.mean(np.abs(raw_disp - d0) < 0.5) < 0.5
    # doctor checks the pair as the model will see it; a pair of another size is one line
    rc, text, err = run_cli(monkeypatch, capsys, "doctor", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--rectify",
                            str(tmp_path / "rig.yaml"))
    assert "checking the pair rectified with" in text, text + err
    assert cv2.imwrite(str(tmp_path / "small.png"), raw_l[:200, :300])
    rc, text, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "small.png"), str(tmp_path / "small.png"), "--model",
                            "sgbm", "--rectify", str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "o2"))
    lines = [ln for ln in (text + err).splitlines() if ln.startswith("error")]
    assert rc == 1 and len(lines) == 1 and "is for 480x360 images" in lines[0], text + err


def test_eval_folder_rectify_scores_raw_views_against_rectified_ground_truth(tmp_path, monkeypatch, capsys) -> None:
    import json

    from stereorisk.camera.rig import write_rig

    rig = rig_views.known_rig()
    rect = rig_views.rectified_rig(rig)
    write_rig(tmp_path / "rig.yaml", rect)
    d0 = 12
    root = tmp_path / "raw"
    for k, seed in enumerate((3, 4)):
        _, _, raw_l, raw_r = rig_views.raw_plane(rect, d0, seed=seed)
        for side, img in (("left", raw_l), ("right", raw_r)):
            (root / side).mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(root / side / f"{k:04d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        gt = np.zeros((rig_views.H, rig_views.W), np.float32)  # in the rectified left frame; 0 = none
        gt[40:-40, 50:-50] = d0  # where both raw views see the plane
        (root / "disp").mkdir(exist_ok=True)
        assert cv2.imwrite(str(root / "disp" / f"{k:04d}.pfm"), gt)
    base = ["eval", "folder", str(root), "--model", "sgbm", "--sgbm-range", "32"]
    rc, text, err = run_cli(monkeypatch, capsys, *base, "--rectify", str(tmp_path / "rig.yaml"), "--json", str(tmp_path / "r.json"))
    assert rc == 0 and "rectifying each pair with" in text, text + err
    got = json.loads((tmp_path / "r.json").read_text())
    # the hand-made truth: every scored pixel is 12 px; SGBM on rectified views of a textured plane finds it
    assert got["pairs"] == 2 and got["metrics"]["all"]["EPE"] < 0.3 and got["settings"]["rectify"].endswith("rig.yaml")
    rc, text, err = run_cli(monkeypatch, capsys, *base, "--json", str(tmp_path / "raw.json"))
    raw = json.loads((tmp_path / "raw.json").read_text())
    assert rc == 0 and raw["metrics"]["all"]["EPE"] > 3 * got["metrics"]["all"]["EPE"] + 0.5, (raw["metrics"], got["metrics"])
    # what --rectify cannot mean is one line
    for extra, why in ((["--predictions", str(tmp_path)], "maps made already"),):
        rc, text, err = run_cli(monkeypatch, capsys, "eval", "folder", str(root), *extra, "--rectify", str(tmp_path / "rig.yaml"))
        lines = [ln for ln in (text + err).splitlines() if ln.startswith("error")]
        assert rc == 1 and len(lines) == 1 and why in lines[0], text + err
    rc, text, err = run_cli(monkeypatch, capsys, "eval", "synthetic", "--limit", "1", "--model", "sgbm", "--rectify", str(tmp_path / "rig.yaml"))
    assert rc == 1 and "rectified already" in text + err, text + err


def test_doctor_fails_rows_that_drift_across_the_frame(tmp_path, monkeypatch, capsys) -> None:
    """The raw pair's median vertical offset is near the limit, but its rows drift by ~2 px toward the
    corners (the right camera turned, distortion in): the rectified pair is fine."""
    from stereorisk.camera.doctor import diagnose

    rect = rig_views.rectified_rig(rig_views.known_rig())
    left, right, raw_l, raw_r = rig_views.raw_plane(rect)
    raw = {c.name: c for c in diagnose(raw_l, raw_r, max_disp=64)}["rectified"]
    good = {c.name: c for c in diagnose(left, right, max_disp=64)}["rectified"]
    assert raw.status == "fail" and "rectify first" in raw.fix, raw
    assert good.status == "ok", good
    # a pair rectified but for the right view rolled by 1 degree about its centre: rows tilt, dy ~ x
    rolled = cv2.warpAffine(right, cv2.getRotationMatrix2D((rig_views.W / 2, rig_views.H / 2), 1.0, 1.0), (rig_views.W, rig_views.H))
    from stereorisk.matching import matches, row_offset_across

    m = matches(left, rolled)
    # the fitted drift against the roll's own offset at the matches: |dy| = |x - cx| sin(1 deg)
    want = np.percentile(np.abs(m[:, 2] - rig_views.W / 2) * np.sin(np.radians(1.0)), 90)
    assert row_offset_across(m, rig_views.W, rig_views.H) == pytest.approx(want, rel=0.25)
    for name, img in (("l.png", raw_l), ("r.png", raw_r)):
        assert cv2.imwrite(str(tmp_path / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    rc, text, err = run_cli(monkeypatch, capsys, "doctor", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--max-disp", "64")
    assert rc == 1 and "across the frame" in " ".join(text.split()), text + err


KALIBR = """cam0:
  camera_model: pinhole
  intrinsics: [458.654, 457.296, 367.215, 248.375]
  distortion_model: radtan
  distortion_coeffs: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
cam1:
  T_cn_cnm1:
  - [0.9999972564778, 0.0023105900560, 0.0003376140997, -0.1100738710]
  - [-0.0023117350180, 0.9999803634, 0.0059640621, 0.0003991113]
  - [-0.0003238397, -0.0059648264, 0.9999821573, -0.0008536299]
  - [0.0, 0.0, 0.0, 1.0]
  camera_model: pinhole
  intrinsics: [457.587, 456.134, 379.999, 255.238]
  distortion_model: radtan
  distortion_coeffs: [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05]
  resolution: [752, 480]
  rostopic: /cam1/image_raw
"""  # written by hand from Kalibr's documentation (camchain.yaml), with EuRoC's published values


def test_a_kalibr_camchain_is_a_rig_for_rectify(tmp_path, monkeypatch, capsys) -> None:
    from stereorisk.camera.calibration import CalibrationError
    from stereorisk.camera.rig import RigError
    from stereorisk.camera.rigfiles import read_rig

    (tmp_path / "camchain.yaml").write_text(KALIBR)
    rig = read_rig(tmp_path / "camchain.yaml")
    assert rig.size == (752, 480) and rig.K1[0, 0] == 458.654 and rig.K2[1, 2] == 255.238
    assert rig.D1.tolist() == [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0]
    assert rig.T.tolist() == [-0.1100738710, 0.0003991113, -0.0008536299] and rig.R[1, 0] == -0.0023117350180
    # points seen through Kalibr's model (cam1 = T_cn_cnm1 cam0) land on one row after rectification
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-1, 1, 100), rng.uniform(-0.6, 0.6, 100), rng.uniform(2, 6, 100)])
    a = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), rig.K1, rig.D1)[0]
    b = cv2.projectPoints(pts, cv2.Rodrigues(rig.R)[0], rig.T, rig.K2, rig.D2)[0]
    ya = cv2.undistortPoints(a, rig.K1, rig.D1, R=rig.R1, P=rig.P1)[:, 0]
    yb = cv2.undistortPoints(b, rig.K2, rig.D2, R=rig.R2, P=rig.P2)[:, 0]
    assert np.abs(ya[:, 1] - yb[:, 1]).max() < 0.01
    with pytest.raises(CalibrationError, match="pass it as `rectify`"):
        read_calibration(tmp_path / "camchain.yaml")
    (tmp_path / "fisheye.yaml").write_text(KALIBR.replace("radtan", "equidistant"))
    (tmp_path / "alias.yaml").write_text(KALIBR.replace("resolution: [752, 480]\n  rostopic: /cam0", "resolution: &r [752, 480]\n  rostopic: /cam0"))
    for name, words in (("fisheye.yaml", "fisheye model is not"), ("alias.yaml", "anchors or aliases")):
        with pytest.raises(RigError, match=words):
            read_rig(tmp_path / name)
    # infer --rectify with it: the rectified views' depth from its own rectification, no --calib
    img = np.random.default_rng(1).integers(0, 256, (480, 752, 3), dtype=np.uint8)
    for name in ("l.png", "r.png"):
        assert cv2.imwrite(str(tmp_path / name), img)
    rc, text, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "sgbm",
                            "--rectify", str(tmp_path / "camchain.yaml"), "--format", "depth", "--no-check", "--out", str(tmp_path / "o"))
    flat = " ".join((text + err).split())
    assert rc == 0 and f"f {rig.P1[0, 0]:.1f} px, baseline {-rig.P2[0, 3] / rig.P2[0, 0]:.4f} m" in flat, flat
    assert (tmp_path / "o" / "l_depth.pfm").is_file()


ZED = """[LEFT_CAM_HD]
fx=700.819
fy=700.819
cx=665.465
cy=371.953
k1=-0.174318
k2=0.0261121
p1=0
p2=0
k3=0

[RIGHT_CAM_HD]
fx=700.257
fy=700.257
cx=637.304
cy=373.425
k1=-0.172731
k2=0.0257849
p1=0
p2=0
k3=0

[STEREO]
Baseline=119.987
TY_HD=0.0123
TZ_HD=-0.0568
CV_HD=0.00327
RX_HD=0.00242
RZ_HD=-0.000768
"""  # written by hand from Stereolabs' documentation of SN*.conf (mm and rad), with a ZED's typical values


def test_a_zed_conf_is_a_rig_at_the_pairs_resolution(tmp_path) -> None:
    from stereorisk.camera.calibration import CalibrationError
    from stereorisk.camera.rig import RigError
    from stereorisk.camera.rigfiles import read_rig

    (tmp_path / "SN1.conf").write_text(ZED)
    rig = read_rig(tmp_path / "SN1.conf", size=(1280, 720))
    assert rig.K1[0, 0] == 700.819 and rig.K2[0, 2] == 637.304 and rig.D1[0] == -0.174318
    R = cv2.Rodrigues(np.array([0.00242, 0.00327, -0.000768]))[0]
    centre = np.array([119.987, 0.0123, -0.0568]) / 1000  # the right camera in the left one's frame, m
    assert np.allclose(rig.R, R) and np.allclose(rig.T, -R @ centre)
    assert rig.rectified().baseline == pytest.approx(0.119987, rel=1e-3)
    # a point through the two raw cameras lands on one rectified row, at a disparity giving its depth
    X = np.array([[0.3, -0.2, 3.0]])
    a = cv2.projectPoints(X, np.zeros(3), np.zeros(3), rig.K1, rig.D1)[0]
    b = cv2.projectPoints(X, cv2.Rodrigues(rig.R)[0], rig.T, rig.K2, rig.D2)[0]
    ya = cv2.undistortPoints(a, rig.K1, rig.D1, R=rig.R1, P=rig.P1)[0, 0]
    yb = cv2.undistortPoints(b, rig.K2, rig.D2, R=rig.R2, P=rig.P2)[0, 0]
    assert abs(ya[1] - yb[1]) < 1e-3
    z = rig.rectified().depth(np.array([[ya[0] - yb[0]]], np.float32))[0, 0]
    assert z == pytest.approx((rig.R1 @ X[0])[2], rel=1e-4)  # its depth in the rectified left camera's frame
    with pytest.raises(RigError, match="the pair is 1000x700"):
        read_rig(tmp_path / "SN1.conf", size=(1000, 700))
    with pytest.raises(RigError, match="with a FHD section"):
        read_rig(tmp_path / "SN1.conf", size=(1920, 1080))
    with pytest.raises(CalibrationError, match="pass it as `rectify`"):
        read_calibration(tmp_path / "SN1.conf")
