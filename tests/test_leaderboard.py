"""Middlebury v3 and ETH3D two-view: the servers' metrics against hand-computed values, eval
middlebury --official against full-resolution scoring done by hand, and submit -> validate on
fixture trees in the real layouts, with hand-broken zips refused for the right reason."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from stereorisk.evaluation import middlebury_eth3d as lb
from stereorisk.evaluation import metrics

from . import fixtures
from .test_bad_inputs import run_cli


def test_eth3d_image_as_its_program_scores_it() -> None:
    """Hand-computed: a NaN and a value beyond the width (4 px) are not estimates (coverage), GT inf
    is not scored, the nocc mask drops one pixel; bad-T over the estimated pixels."""
    pred = np.array([[1.0, 4.0, np.nan, 100.0], [2.2, 2.0, 2.0, 2.0]], np.float32)
    gt = np.array([[2.0, 2.0, 2.0, 2.0], [2.0, np.inf, 2.0, 2.0]], np.float32)
    nocc = np.array([[255, 255, 255, 255], [255, 255, 128, 255]], np.uint8)
    r = metrics.eth3d_image(pred, gt, nocc)
    a = r["all"]  # 7 GT pixels, 5 estimates with errors 1, 2, 0.2, 0, 0
    assert a["coverage"] == pytest.approx(5 / 7)
    assert (a["bad-0.5"], a["bad-1"], a["bad-2"], a["bad-4"]) == pytest.approx((40.0, 20.0, 0.0, 0.0))
    assert a["avgerr"] == pytest.approx(3.2 / 5, rel=1e-6) and a["rms"] == pytest.approx(np.sqrt(5.04 / 5), rel=1e-6)
    assert (a["A50"], a["A90"], a["A95"], a["A99"]) == pytest.approx((0.2, 2.0, 2.0, 2.0), rel=1e-6)  # sorted[floor(n q)]
    n = r["noc"]  # without (1, 2): 6 GT pixels, errors 1, 2, 0.2, 0
    assert n["coverage"] == pytest.approx(4 / 6) and n["bad-0.5"] == pytest.approx(50.0) and n["A50"] == pytest.approx(1.0)
    none = metrics.eth3d_image(np.full_like(gt, np.nan), gt, nocc)["all"]  # no estimate: the program's worst result
    assert none["bad-1"] == 100.0 and none["avgerr"] == np.inf and none["coverage"] == 0.0


def test_middlebury_sdk_upsamples_clips_and_counts_invalid_as_bad() -> None:
    """Hand-computed at H (scale 2): [[1, inf]] becomes [[2, 2, inf, inf]] x 2 rows."""
    pred = np.array([[1.0, np.inf]], np.float32)
    gt = np.array([[2.0, 3.5, 1.0, np.inf], [0.5, 2.2, 7.0, 9.0]], np.float32)
    nocc = np.array([[255, 255, 255, 255], [128, 255, 255, 255]], np.uint8)
    r = metrics.middlebury_sdk(pred, gt, nocc, ndisp=10)
    a = r["all"]  # 7 scored; valid errors 0, 1.5, 1.5, 0.2; 3 invalid
    assert (a["bad-0.5"], a["bad-1"], a["bad-2"], a["bad-4"]) == pytest.approx((500 / 7, 500 / 7, 300 / 7, 300 / 7))
    assert a["invalid"] == pytest.approx(300 / 7) and a["avgerr"] == pytest.approx(0.8, rel=1e-6)
    assert a["rms"] == pytest.approx(np.sqrt(4.54 / 4), rel=1e-6)
    n = r["noc"]  # without (1, 0): 6 scored; valid errors 0, 1.5, 0.2
    assert n["bad-0.5"] == pytest.approx(400 / 6) and n["avgerr"] == pytest.approx(1.7 / 3, rel=1e-6)
    # clipped to [0, scale * ndisp] (ndisp at the map's resolution)
    clipped = metrics.middlebury_sdk(np.array([[-3.0, 12.0]], np.float32), np.array([[0.0, 5.0]], np.float32),
                                     np.full((1, 2), 255, np.uint8), ndisp=5)["all"]
    assert clipped["avgerr"] == 0.0 and clipped["bad-0.5"] == 0.0
    with pytest.raises(ValueError, match="exactly 1, 2 or 4 times"):
        metrics.middlebury_sdk(np.zeros((1, 1), np.float32), gt, nocc, ndisp=10)  # 4x2 is not 1/2/4 x 1x1
    assert metrics.weighted_mean({"a": {"all": {"x": 1.0}}, "b": {"all": {"x": 4.0}}}, {"a": 8, "b": 4})["all"]["x"] == pytest.approx(2.0)


def test_official_middlebury_scores_at_full_resolution_as_by_hand(tmp_path: Path, monkeypatch, capsys) -> None:
    """A prediction that is the full-resolution GT downsampled to Q (values / 4, every 4th pixel, plus
    an error on some rows): bad-2.0 at full size, computed by hand, weighted as the table weighs."""
    scenes = ("Adirondack", "ArtL")  # weights 8 and 4
    truth = fixtures.middlebury_tree(tmp_path / "M", scenes, res="Q", size=(16, 24))
    preds = tmp_path / "preds"
    rng = np.random.default_rng(0)
    want = {}
    for scene in scenes:
        gt, mask = truth[scene]["gt"], truth[scene]["mask"]
        q = np.where(np.isfinite(gt[::4, ::4]), gt[::4, ::4], 5.0) / 4
        q[rng.random(q.shape) < 0.3] += 0.75  # 3 px at full resolution: bad there
        fixtures.write_pfm(preds / f"{scene}.pfm", q.astype(np.float32))
        up = np.kron(q.astype(np.float32), np.ones((4, 4), np.float32)) * 4
        err = np.abs(np.clip(up, 0, 4 * 16) - gt)
        scored = np.isfinite(gt) & (mask == 255)
        want[scene] = 100.0 * (err[scored] > 2).mean()
    rc, text, err = run_cli(monkeypatch, capsys, "eval", "middlebury", str(tmp_path / "M"), "--official", "--predictions", str(preds),
                            "--json", str(tmp_path / "r.json"))
    assert rc == 0, text + err
    r = json.loads((tmp_path / "r.json").read_text())
    for scene in scenes:
        assert r["per_scene"][scene]["noc"]["bad-2"] == pytest.approx(want[scene], abs=1e-9)
    assert r["metrics"]["noc"]["bad-2"] == pytest.approx((8 * want["Adirondack"] + 4 * want["ArtL"]) / 12, abs=1e-9)
    assert "scored at full resolution" in " ".join(text.split())
    # the server's scale rule: bad-2.0 at F is bad-0.5 at Q on these maps (Q metrics scored at Q differ)
    (tmp_path / "M" / "trainingF" / "ArtL" / "disp0GT.pfm").unlink()
    rc, text, err = run_cli(monkeypatch, capsys, "eval", "middlebury", str(tmp_path / "M"), "--official", "--predictions", str(preds))
    lines = [ln for ln in (text + err).splitlines() if ln.startswith("error")]
    assert rc == 1 and len(lines) == 1 and "trainingF/ArtL/disp0GT.pfm" in lines[0], text + err


@pytest.fixture(scope="module")
def trees(tmp_path_factory) -> dict:
    """Both benchmarks' official scene sets, tiny, and a submission of each made with SGBM."""
    import contextlib
    import io

    from typer.testing import CliRunner

    from stereorisk.cli.app import app

    root = tmp_path_factory.mktemp("boards")
    m = fixtures.middlebury_tree(root / "MiddEval3", lb.MIDDLEBURY_TRAINING, lb.MIDDLEBURY_TEST, res="Q", size=(24, 64), full=False)
    e = fixtures.eth3d_tree(root / "ETH3D", lb.ETH3D_TRAINING, lb.ETH3D_TEST, size=(24, 64))
    out = {"root": root, "middlebury": m, "eth3d": e}
    runner = CliRunner()
    with contextlib.redirect_stderr(io.StringIO()):
        for name, tree, extra in (("middlebury", "MiddEval3", ["--resolution", "Q", "--alg", "SGBMtest"]), ("eth3d", "ETH3D", [])):
            r = runner.invoke(app, ["submit", name, str(root / tree), "--model", "sgbm", *extra,
                                    "--out", str(root / f"{name}.zip")])
            assert r.exit_code == 0, r.output
            out[f"{name}_out"] = r.output
    return out


def _rewrite(src: Path, dst: Path, change) -> None:
    """Copy a zip, member by member, through ``change(name, data) -> data or None`` (None drops it)."""
    with zipfile.ZipFile(src) as a, zipfile.ZipFile(dst, "w") as b:
        for info in a.infolist():
            data = change(info.filename, a.read(info))
            if data is not None:
                b.writestr(info.filename, data)


def _validate(monkeypatch, capsys, bench: str, zip_path: Path, data: Path | None) -> tuple[int, str]:
    rc, text, err = run_cli(monkeypatch, capsys, "validate", bench, str(zip_path), *(["--data", str(data)] if data else []))
    return rc, " ".join((text + err).split())


def test_submit_writes_what_validate_accepts(trees, monkeypatch, capsys) -> None:
    root = trees["root"]
    with zipfile.ZipFile(root / "middlebury.zip") as z:
        names = set(z.namelist())
        disp = lb.parse_pfm(z.read("trainingQ/Adirondack/disp0SGBMtest.pfm"))
        seconds = float(z.read("testQ/Plants/timeSGBMtest.txt"))
    assert len(names) == 2 * 30 and "testQ/Plants/disp0SGBMtest.pfm" in names and seconds > 0
    assert disp.shape == (24, 64) and np.isfinite(disp).all()
    with zipfile.ZipFile(root / "eth3d.zip") as z:
        assert len(z.namelist()) == 2 * 47 and z.read("low_res_two_view/tunnel_3s.txt").decode().startswith("runtime ")
    for bench, tree in (("middlebury", "MiddEval3"), ("eth3d", "ETH3D")):
        for data in (None, root / tree):  # the official lists; the tree's scenes, sizes and orientation
            rc, text = _validate(monkeypatch, capsys, bench, root / f"{bench}.zip", data)
            assert rc == 0 and "the layout is what the" in text, text


@pytest.mark.parametrize("breakage, check", [
    ("missing scene", "scenes"), ("wrong size", "image sizes"), ("NaN", "values"), ("inf in dense", "values"),
    ("no timing", "timing files"), ("bad timing", "timing files"), ("upside down", "orientation"),
    ("colour PFM", "float32 PFMs"), ("inside a folder", "other files"),
])
def test_a_broken_middlebury_zip_is_refused_with_the_reason(trees, tmp_path, monkeypatch, capsys, breakage, check) -> None:
    root = trees["root"]
    target = "trainingQ/Adirondack/disp0SGBMtest.pfm"
    gt = trees["middlebury"]["Adirondack"]["gt_res"]

    def change(name: str, data: bytes):
        if breakage == "missing scene" and name.startswith("testQ/Hoops/"):
            return None
        if breakage == "no timing" and name == "testQ/Hoops/timeSGBMtest.txt":
            return None
        if breakage == "bad timing" and name == "testQ/Hoops/timeSGBMtest.txt":
            return b"runtime 1.0\n"  # ETH3D's format is not Middlebury's
        if breakage == "inside a folder":
            return None if name == target else data
        if name != target:
            return data
        d = lb.parse_pfm(data)
        if breakage == "wrong size":
            return lb.encode_pfm(d[:, :-8])
        if breakage == "NaN":
            d[3, 3] = np.nan
        if breakage == "inf in dense":
            d[0, :] = np.inf
        if breakage == "upside down":  # the GT itself written top row first
            return b"Pf\n64 24\n-1\n" + np.ascontiguousarray(gt, "<f4").tobytes()
        if breakage == "colour PFM":
            return b"PF\n64 24\n-1\n" + np.zeros((24, 64, 3), "<f4").tobytes()
        return lb.encode_pfm(d)

    bad = tmp_path / "bad.zip"
    _rewrite(root / "middlebury.zip", bad, change)
    if breakage == "inside a folder":
        with zipfile.ZipFile(bad, "a") as z:
            z.writestr("results/" + target, lb.encode_pfm(gt))
    rc, text = _validate(monkeypatch, capsys, "middlebury", bad, root / "MiddEval3")
    assert rc == 1 and check in text.split("the server would reject this zip:")[-1], text
    assert "Traceback" not in text


def test_a_broken_eth3d_zip_is_refused_and_sgbm_has_no_sparse_maps(trees, tmp_path, monkeypatch, capsys) -> None:
    root = trees["root"]
    for breakage, check in (("missing", "scenes"), ("timing", "timing files"), ("nan", "values")):
        def change(name: str, data: bytes):
            if breakage == "missing" and name.startswith("low_res_two_view/lakeside_1l."):
                return None
            if breakage == "timing" and name == "low_res_two_view/lakeside_1l.txt":
                return b"0.25\n"  # Middlebury's format is not ETH3D's
            if breakage == "nan" and name == "low_res_two_view/electro_1l.pfm":
                d = lb.parse_pfm(data)
                d[0, 0] = np.nan
                return lb.encode_pfm(d)
            return data

        _rewrite(root / "eth3d.zip", tmp_path / f"{breakage}.zip", change)
        rc, text = _validate(monkeypatch, capsys, "eth3d", tmp_path / f"{breakage}.zip", None)
        assert rc == 1 and check in text.split("the server would reject this zip:")[-1], (breakage, text)
    # +inf is an ETH3D value (it lowers the coverage), and a sparse Middlebury map's
    def inf(name: str, data: bytes):
        if name == "low_res_two_view/electro_1l.pfm":
            d = lb.parse_pfm(data)
            d[0, :] = np.inf
            return lb.encode_pfm(d)
        return data

    _rewrite(root / "eth3d.zip", tmp_path / "inf.zip", inf)
    assert _validate(monkeypatch, capsys, "eth3d", tmp_path / "inf.zip", None)[0] == 0
    rc, text, err = run_cli(monkeypatch, capsys, "submit", "middlebury", str(root / "MiddEval3"), "--model", "sgbm", "--max-risk", "1",
                            "--out", str(tmp_path / "s.zip"))
    lines = [ln for ln in (text + err).splitlines() if ln.startswith("error")]
    assert rc == 1 and len(lines) == 1 and "no risk map" in lines[0] and not (tmp_path / "s.zip").exists()
    rc, text, err = run_cli(monkeypatch, capsys, "submit", "middlebury", str(root / "MiddEval3"), "--model", "sgbm", "--alg", "my alg",
                            "--out", str(tmp_path / "s.zip"))
    assert rc == 1 and "letters and digits" in text + err


def test_a_sparse_middlebury_map_may_hold_inf(tmp_path, monkeypatch, capsys) -> None:
    """The writer's dense + sparse pair (as --max-risk writes it): +inf in the _s map is a hole."""
    m = fixtures.middlebury_tree(tmp_path / "M", ("Adirondack",), ("Plants",), size=(16, 24), full=False)
    scenes = lb.middlebury_scenes(tmp_path / "M", "Q")
    with zipfile.ZipFile(tmp_path / "z.zip", "w"):
        pass
    archive = lb.LeaderboardZip("middlebury", tmp_path / "z.zip", "Q", "Mine")
    for s in scenes:
        disp = m["Adirondack"]["gt_res"]
        archive.add(s, disp, 0.5, sparse=np.where(np.arange(24) < 12, disp, np.inf).astype(np.float32))
    archive.close()
    rc, text = _validate(monkeypatch, capsys, "middlebury", tmp_path / "z.zip", tmp_path / "M")
    assert rc == 0, text
    with zipfile.ZipFile(tmp_path / "z.zip") as z:
        sparse = lb.parse_pfm(z.read("trainingQ/Adirondack/disp0Mine_s.pfm"))
    assert np.isinf(sparse[:, 12:]).all() and np.array_equal(sparse[:, :12], m["Adirondack"]["gt_res"][:, :12])


@pytest.mark.parametrize("bench, tree, gt", [("middlebury", "MiddEval3", "trainingQ/Adirondack/disp0GT.pfm"),
                                             ("eth3d", "ETH3D", "two_view_training_gt/delivery_area_1l/disp0GT.pfm")])
def test_an_unreadable_training_ground_truth_is_one_line(trees, tmp_path, monkeypatch, capsys, bench, tree, gt) -> None:
    """Issue 53, class 9: a truncated ``disp0GT.pfm`` under --data (a traceback before; ETH3D after an
    OpenCV ``[ERROR]`` log line) is one line naming the file, read by our own PFM decoder."""
    import shutil

    data = tmp_path / tree
    shutil.copytree(trees["root"] / tree, data)
    target = data / gt
    assert target.is_file()
    target.write_bytes(target.read_bytes()[:40])
    rc, text = _validate(monkeypatch, capsys, bench, trees["root"] / f"{bench}.zip", data)
    assert rc != 0 and "Traceback" not in text and "[ERROR]" not in text, text
    assert "disp0GT.pfm: the training ground truth cannot be read" in text, text
