"""`stereorisk infer` and `stereorisk submit`: outputs decoded by other libraries, pairing, zips in
the benchmarks' exact layout, devices and bad inputs."""

from __future__ import annotations

import zipfile
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from stereorisk.cli.app import app
from stereorisk.errors import StereoRiskError
from stereorisk.colormap import disparity_to_color
from stereorisk.runtime.predict import Predictor

from . import fixtures


@pytest.fixture(scope="module")
def onnx_model(ckpt: Path) -> Path:
    r = CliRunner().invoke(app, ["export", "--onnx", "--dynamic", "--checkpoint", str(ckpt), "--height", "64",
                                 "--width", "96", "--out", str(ckpt.with_name("tiny"))])
    assert r.exit_code == 0, r.output
    return ckpt.with_name("tiny.onnx")


def _run(*args: str) -> tuple[int, str, object]:
    r = CliRunner().invoke(app, list(args))
    return r.exit_code, r.output, r.exception


def _pair(tmp_path: Path, name: str = "frame.png", h: int = 40, w: int = 70, seed: int = 0) -> tuple[Path, Path]:
    rng = np.random.default_rng(seed)
    lp, rp = tmp_path / "L" / name, tmp_path / "R" / name
    fixtures.shifted_pair(lp, rp, rng, h, w, 4)
    return lp, rp


def _reference(model: Path, lp: Path, rp: Path) -> np.ndarray:
    rgb = lambda p: cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)  # noqa: E731
    return Predictor.from_path(model)(rgb(lp), rgb(rp))


def test_colour_map_matches_the_devkit_anchors() -> None:
    # The devkit's table: segment ends at cumulative weights 114, 299, 413, 587, 701, 886 of 1000.
    d = np.array([[0.0, 11.4, 29.9, 41.3, 58.7, 70.1, 88.6, 100.0, 5.7, np.nan]])
    want = [[0, 0, 0], [0, 0, 255], [255, 0, 0], [255, 0, 255], [0, 255, 0], [0, 255, 255], [255, 255, 0],
            [255, 255, 255], [0, 0, 128], [0, 0, 0]]
    np.testing.assert_array_equal(disparity_to_color(d, 100.0)[0], want)
    assert disparity_to_color(d[:, :8])[0, -1].tolist() == [255, 255, 255]  # default max: the map's own


@pytest.mark.parametrize("which", ["ckpt", "onnx_model"])
def test_infer_writes_every_format_decodable_by_other_libraries(which: str, request, tmp_path: Path) -> None:
    model = request.getfixturevalue(which)
    lp, rp = _pair(tmp_path)
    out = tmp_path / "out dir ü"  # spaces and non-ASCII must work
    code, output, exc = _run("infer", str(lp), str(rp), "--model", str(model), "--out", str(out),
                             "--format", "png16,pfm", "--format", "npy", "--format", "color", "--device", "cpu")
    assert code == 0, (output, exc)
    ref = _reference(model, lp, rp)
    png = np.asarray(Image.open(out / "frame_disp.png"))  # Pillow, not OpenCV, decodes the 16-bit PNG
    assert png.dtype == np.uint16 and png.shape == (40, 70)
    np.testing.assert_array_equal(png, np.clip(np.round(ref * 256), 1, 65535).astype(np.uint16))
    assert np.abs(png / 256.0 - ref).max() <= 0.5 / 256 + 1e-6
    np.testing.assert_allclose(cv2.imread(str(out / "frame_disp.pfm"), cv2.IMREAD_UNCHANGED), ref, atol=1e-5)
    np.testing.assert_array_equal(np.load(out / "frame_disp.npy"), ref)
    colour = np.asarray(Image.open(out / "frame_color.png").convert("RGB"))
    np.testing.assert_array_equal(colour, disparity_to_color(ref, float(np.percentile(ref, 99))))  # the frame's 99th percentile
    assert "1 frame(s)" in output and "ms/frame" in output


def test_folders_and_globs_pair_by_name_and_never_overwrite(ckpt: Path, tmp_path: Path) -> None:
    for i, name in enumerate(["b.png", "a.png", "c.png"]):
        _pair(tmp_path, name, seed=i)
    out = tmp_path / "out"
    code, output, exc = _run("infer", str(tmp_path / "L"), str(tmp_path / "R"), "--model", str(ckpt), "--out", str(out),
                             "--format", "npy")
    assert code == 0, (output, exc)
    assert sorted(p.name for p in out.iterdir()) == ["a_disp.npy", "b_disp.npy", "c_disp.npy"]
    for name in ("a", "b", "c"):  # each output belongs to its own pair
        ref = _reference(ckpt, tmp_path / "L" / f"{name}.png", tmp_path / "R" / f"{name}.png")
        np.testing.assert_array_equal(np.load(out / f"{name}_disp.npy"), ref)
    before = (out / "a_disp.npy").read_bytes()
    code, _, exc = _run("infer", str(tmp_path / "L"), str(tmp_path / "R"), "--model", str(ckpt), "--out", str(out),
                        "--format", "npy")
    assert code == 1 and isinstance(exc, StereoRiskError) and "`force`" in str(exc)
    assert (out / "a_disp.npy").read_bytes() == before
    code, output, exc = _run("infer", str(tmp_path / "L" / "*.png"), str(tmp_path / "R" / "*.png"), "--model", str(ckpt),
                             "--out", str(out), "--format", "npy", "--force")
    assert code == 0 and "3 frame(s)" in output, (output, exc)
    (tmp_path / "R" / "c.png").unlink()
    code, _, exc = _run("infer", str(tmp_path / "L"), str(tmp_path / "R"), "--model", str(ckpt), "--out", str(out))
    assert code == 1 and "no partner of the same name" in str(exc) and "c.png" in str(exc)


@pytest.mark.parametrize("kind", ["gray", "rgba", "u16"])
def test_gray_rgba_and_16_bit_inputs_are_converted(kind: str, ckpt: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    base = fixtures.rgb(rng, 40, 70)
    conv = {"gray": lambda a: cv2.cvtColor(a, cv2.COLOR_RGB2GRAY),
            "rgba": lambda a: cv2.cvtColor(a, cv2.COLOR_RGB2BGRA),
            "u16": lambda a: cv2.cvtColor(a, cv2.COLOR_RGB2BGR).astype(np.uint16) * 257}[kind]
    for side, img in (("l.png", base), ("r.png", np.roll(base, -2, axis=1))):
        assert cv2.imwrite(str(tmp_path / side), conv(img))
    code, output, exc = _run("infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", str(ckpt),
                             "--out", str(tmp_path / "o"), "--format", "npy")
    assert code == 0, (output, exc)
    # documented conversion: gray replicated to RGB, alpha dropped, 16-bit scaled by 255/65535
    expect = {"gray": lambda a: np.repeat(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)[..., None], 3, 2),
              "rgba": lambda a: a, "u16": lambda a: a}[kind]
    ref = Predictor.from_path(ckpt)(expect(base), expect(np.roll(base, -2, axis=1)))
    np.testing.assert_array_equal(np.load(tmp_path / "o" / "l_disp.npy"), ref)


def test_infer_bad_inputs_are_one_line_errors(ckpt: Path, onnx_model: Path, tmp_path: Path, monkeypatch) -> None:
    lp, rp = _pair(tmp_path)
    out = tmp_path / "o"
    small = tmp_path / "small.png"
    fixtures.write_rgb(small, np.zeros((12, 12, 3), np.uint8))
    other = tmp_path / "other.png"
    fixtures.write_rgb(other, np.zeros((40, 72, 3), np.uint8))
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png at all")
    bad_contract = tmp_path / "future.onnx"
    proto = onnx.load(str(onnx_model))
    for p in proto.metadata_props:
        if p.key == "format_version":
            p.value = "99"
    onnx.save(proto, str(bad_contract))
    cases = [
        ((str(tmp_path / "missing.png"), str(rp)), "no such file"),
        ((str(lp), str(other)), "differ in size"),
        ((str(junk), str(junk)), "not a readable image"),
        ((str(small), str(small)), "smaller than the minimum"),
        ((str(lp), str(rp), "--model", str(bad_contract)), "contract version 99"),
        ((str(lp), str(rp), "--model", str(onnx_model), "--device", "cuda"), "`device` cuda"),
        ((str(lp), str(rp), "--model", str(ckpt), "--device", "cuda"), "`device` cuda"),
        ((str(lp), str(tmp_path / "R")), "is a folder but"),
    ]
    if torch.cuda.is_available():
        cases = [c for c in cases if "cuda" not in c[0]]
    for args, msg in cases:
        extra = () if "--model" in args else ("--model", str(ckpt))
        code, output, exc = _run("infer", *args, *extra, "--out", str(out), "--force")
        assert code == 1 and isinstance(exc, StereoRiskError), (args, output, exc)
        assert msg in str(exc) and "\n" not in str(exc), (args, str(exc))
    assert not out.exists() or not any(out.iterdir())  # nothing half-written
    code, output, _ = _run("infer", str(lp), str(rp), "--model", str(ckpt), "--format", "jpeg")
    assert code == 2 and "--format" in output
    monkeypatch.setattr("stereorisk.runtime.predict.MODELS_DIR", tmp_path / "none")
    code, _, exc = _run("infer", str(lp), str(rp), "--out", str(out))
    assert code == 1 and "no default model is installed" in str(exc)


@pytest.mark.parametrize("bench,count,member", [("kitti15", 200, "disp_0/{:06d}_10.png"), ("kitti12", 195, "{:06d}_10.png")])
def test_submit_writes_the_benchmark_layout(bench: str, count: int, member: str, onnx_model: Path, tmp_path: Path) -> None:
    root = tmp_path / bench
    fixtures.kitti_test_tree(root, bench, count)
    zpath = tmp_path / "sub.zip"
    code, output, exc = _run("submit", bench, str(root), "--model", str(onnx_model), "--out", str(zpath), "--device", "cpu")
    assert code == 0, (output, exc)
    assert "upload" in output and "CPUExecutionProvider" in output
    with zipfile.ZipFile(zpath) as z:
        names = z.namelist()
        assert names == [member.format(i) for i in range(count)]
        sides = ("image_2", "image_3") if bench == "kitti15" else ("colored_0", "colored_1")
        pred = Predictor.from_path(onnx_model)
        for i in (0, 1, 2, count - 1):
            raw = np.asarray(Image.open(z.open(names[i])))
            name = f"{i:06d}_10.png"
            left = cv2.cvtColor(cv2.imread(str(root / "testing" / sides[0] / name)), cv2.COLOR_BGR2RGB)
            right = cv2.cvtColor(cv2.imread(str(root / "testing" / sides[1] / name)), cv2.COLOR_BGR2RGB)
            assert raw.dtype == np.uint16 and raw.shape == left.shape[:2]  # the input's own size
            assert np.abs(raw / 256.0 - pred(left, right)).max() <= 0.5 / 256 + 1e-5
    # ROOT may also be the testing/ folder itself; an existing zip is kept without --force
    code, _, exc = _run("submit", bench, str(root / "testing"), "--model", str(onnx_model), "--out", str(zpath), "--limit", "2")
    assert code == 1 and "--force" in str(exc)


def test_submit_refuses_incomplete_sets_and_leaves_no_zip_when_interrupted(ckpt: Path, tmp_path: Path, monkeypatch) -> None:
    root = tmp_path / "k15"
    fixtures.kitti_test_tree(root, "kitti15", 200, skip=("image_3/000002_10.png",))
    zpath = tmp_path / "sub.zip"
    code, _, exc = _run("submit", "kitti15", str(root), "--model", str(ckpt), "--out", str(zpath))
    assert code == 1 and "incomplete" in str(exc) and "image_3/000002_10.png" in str(exc)
    code, output, exc = _run("submit", "kitti15", str(root), "--model", str(ckpt), "--out", str(zpath), "--limit", "2")
    assert code == 0 and "dry run" in output, (output, exc)
    assert len(zipfile.ZipFile(zpath).namelist()) == 2
    code, _, exc = _run("submit", "kitti15", str(tmp_path / "nowhere"), "--model", str(ckpt), "--out", str(tmp_path / "x.zip"))
    assert code == 1 and "no such folder" in str(exc)

    calls = {"n": 0}
    real = Predictor.__call__

    def interrupted(self, left, right):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(self, left, right)

    monkeypatch.setattr(Predictor, "__call__", interrupted)
    target = tmp_path / "interrupted.zip"
    code, _, _ = _run("submit", "kitti15", str(root), "--model", str(ckpt), "--out", str(target), "--limit", "2")
    assert code != 0 and not target.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".interrupted")]  # no temp file left


def test_shipped_model_risk_map_predicts_its_own_errors() -> None:
    """The shipped ONNX model carries the risk output, and on the sample scenes (ground truth decoded
    by OpenCV) pixels it rates low-risk are far more accurate than those it rates high-risk."""
    from stereorisk.runtime.predict import DEFAULT_MODEL

    root = Path(__file__).resolve().parents[1] / "samples" / "synthetic"
    pred = Predictor.from_path(DEFAULT_MODEL, risk=True)
    rgb = lambda p: cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)  # noqa: E731
    low, high = [], []
    for name in ("0007_000000.png", "0007_000001.png", "0007_000002.png"):
        disp, risk = pred.predict(rgb(root / "left" / name), rgb(root / "right" / name))
        gt = cv2.imread(str(root / "disp" / name.replace(".png", ".pfm")), cv2.IMREAD_UNCHANGED)
        err = np.abs(disp - gt)[gt > 0]
        r = risk[gt > 0]
        # mean, not median: a well-matched scene's riskiest quarter is mostly fine pixels plus the
        # few large errors the risk map exists to flag
        low.append(float(err[r <= np.quantile(r, 0.25)].mean()))
        high.append(float(err[r >= np.quantile(r, 0.75)].mean()))
        # the raw Laplacian risk is at least sigma (1.1 px); the strictly increasing calibration table
        # maps that floor to the lowest calibrated risk there is (its knots may start below it)
        table = pred.info["risk_table"]
        assert table[0][0] >= 0 and (risk >= np.interp(1.1 - 1e-3, *table) - 1e-6).all()
    # within each scene (their difficulty differs); measured: 1.08, 0.16, 0.09 px vs 7.0, 4.0, 3.9 px
    assert all(h > 3 * lo for lo, h in zip(low, high)), (low, high)


def test_the_colour_scale_is_not_set_by_one_outlier(tmp_path: Path) -> None:
    from stereorisk.infer.outputs import write_outputs
    from stereorisk.colormap import robust_max

    disp = np.tile(np.linspace(0, 60, 100, dtype=np.float32), (50, 1))
    disp[10, 10] = 178.0  # one phantom near point
    assert robust_max(disp) == pytest.approx(float(np.percentile(disp, 99)))
    write_outputs(disp, {"color": tmp_path / "c.png"})
    colour = np.asarray(Image.open(tmp_path / "c.png").convert("RGB"))
    # the scene's near end (60 px) is drawn near white, as without the outlier; the devkit's own max would draw it dark
    np.testing.assert_array_equal(colour[0], disparity_to_color(disp[:1], float(np.percentile(disp, 99)))[0])
    assert colour[0, -1].sum() > 600 and disparity_to_color(disp)[0, -1].sum() < 400
