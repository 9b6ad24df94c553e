"""Intervals and quantiles end to end: a checkpoint's lower/upper maps are the quantiles of its own
refined-stage density (recomputed here in float64 by brute force from the volume the network hands
its head), the export's lower/upper outputs match eager on onnxruntime and OpenVINO, ``infer``
writes them as PFMs that OpenCV decodes to the same maps, and bad requests are one line."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from stereorisk.nn import model as model_mod
from stereorisk.runtime import ContractError, check_contract, openvino_available
from stereorisk.runtime.predict import Predictor

from . import fixtures
from .test_bad_inputs import run_cli as bad_inputs_run_cli
from .test_quantile import quantile64


def run_cli(monkeypatch, capsys, *args: str) -> tuple[int, str]:
    rc, out, err = bad_inputs_run_cli(monkeypatch, capsys, *args)
    return rc, out + err


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("interval")
    ckpt = fixtures.tiny_checkpoint(root / "tiny.pt")
    rng = np.random.default_rng(7)
    left = fixtures.shifted_pair(root / "l.png", root / "r.png", rng, 64, 96, 4)
    right = np.roll(left, -4, axis=1)
    return {"root": root, "ckpt": ckpt, "left": left, "right": right}


def test_a_checkpoints_interval_is_the_quantiles_of_its_own_density(world, monkeypatch) -> None:
    seen = {}
    real = model_mod.StereoNet.head_outputs

    def capture(self, y, prob, disp, scale=1):  # the volume the network hands its last head
        seen.update(prob=prob.detach().double(), disp=disp.detach().double(), half=real(self, y, prob, disp, 1))
        return real(self, y, prob, disp, scale)

    monkeypatch.setattr(model_mod.StereoNet, "head_outputs", capture)
    pred = Predictor.from_path(world["ckpt"], interval=0.8)
    maps = pred.predict_maps(world["left"], world["right"])
    assert pred.outputs == ("disparity", "lower", "upper")
    prob, disp = seen["prob"], seen["disp"]
    assert pred.info["kernel"] == "laplacian" and pred.info["sigma"] == pytest.approx(1.1)
    # the network's half-resolution quantile maps against a float64 brute force at 60 random pixels
    rng = np.random.default_rng(12)
    h2, w2 = prob.shape[2:]
    for name, tau, got in (("lower", 0.1, seen["half"][1]), ("upper", 0.9, seen["half"][2])):
        for i, j in zip(rng.integers(0, h2, 60), rng.integers(0, w2, 60)):
            ref = quantile64(prob[0, :, i, j].numpy(), disp[0, :, i, j].numpy(), tau, "laplacian")
            assert abs(float(got[0, i, j]) - ref) < 2e-3, (name, i, j)
    # and what the Predictor returns is those maps upsampled like the disparity, cropped to the pair
    for k, name in ((1, "lower"), (2, "upper")):
        up = torch.nn.functional.interpolate(seen["half"][k][:, None], scale_factor=2.0, mode="bilinear",
                                             align_corners=False)[0, 0].numpy()
        assert np.abs(maps[name] - up[:64, :96]).max() < 1e-4, name
    assert (maps["lower"] <= maps["disparity"] + 1e-4).all() and (maps["disparity"] <= maps["upper"] + 1e-4).all()
    quant = Predictor.from_path(world["ckpt"], quantile=0.9).predict_maps(world["left"], world["right"])
    assert np.abs(quant["disparity"] - maps["upper"]).max() < 1e-4


@pytest.fixture(scope="module")
def export(world) -> Path:
    from stereorisk.export import ExportOptions, export_checkpoint

    result = export_checkpoint(world["ckpt"], ExportOptions(formats=("onnx",), dynamic=True, interval=0.9,
                                                            out=world["root"] / "tiny-interval"))
    checks = [c for cs in result.checks.values() for c in cs]
    assert {c.output for c in checks} == {"disparity", "lower", "upper"} and all(c.passed for c in checks)
    return world["root"] / "tiny-interval.onnx"


@pytest.fixture(scope="module")
def plain_export(world) -> Path:
    from stereorisk.export import ExportOptions, export_checkpoint

    export_checkpoint(world["ckpt"], ExportOptions(formats=("onnx",), dynamic=True, verify=False,
                                                   out=world["root"] / "tiny-plain"))
    return world["root"] / "tiny-plain.onnx"


@pytest.mark.parametrize("device", ["cpu", "openvino"])
def test_the_exported_interval_matches_eager_on_each_runtime(world, export, device) -> None:
    if device == "openvino" and not openvino_available():
        pytest.skip("OpenVINO not installed")
    rng = np.random.default_rng(8)
    left = fixtures.rgb(rng, 256, 288)  # OpenVINO runs this network from 256 px per side
    right = np.roll(left, -5, axis=1)
    got = Predictor.from_path(export, device=device, interval="auto")
    assert got.interval == pytest.approx(0.9) and got.outputs == ("disparity", "lower", "upper")
    want = Predictor.from_path(world["ckpt"], interval=0.9).predict_maps(left, right)
    maps = got.predict_maps(left, right)
    for name in ("disparity", "lower", "upper"):
        diff = np.abs(maps[name] - want[name])
        assert np.percentile(diff, 99.9) < 0.05 and (diff > 1.0).mean() < 1e-3, (device, name, diff.max())


def test_infer_writes_the_interval_as_pfms(world, export, monkeypatch, capsys) -> None:
    root = world["root"]
    rc, text = run_cli(monkeypatch, capsys, "infer", str(root / "l.png"), str(root / "r.png"), "--model", str(export),
                       "--format", "pfm,interval", "--out", str(root / "o1"))
    assert rc == 0, text
    maps = Predictor.from_path(export, interval="auto").predict_maps(world["left"], world["right"])
    for name, stem in (("disparity", "disp"), ("lower", "lower"), ("upper", "upper")):
        decoded = cv2.imread(str(root / "o1" / f"l_{stem}.pfm"), cv2.IMREAD_UNCHANGED)
        assert decoded.shape == (64, 96) and np.abs(decoded - maps[name]).max() < 1e-5, name
    # --quantile 0.95 on this export: its upper end as the disparity
    rc, text = run_cli(monkeypatch, capsys, "infer", str(root / "l.png"), str(root / "r.png"), "--model", str(export),
                       "--format", "pfm", "--quantile", "0.95", "--out", str(root / "o2"))
    assert rc == 0 and "0.95-quantile" in text, text
    decoded = cv2.imread(str(root / "o2" / "l_disp.pfm"), cv2.IMREAD_UNCHANGED)
    assert np.abs(decoded - maps["upper"]).max() < 1e-5


def test_interval_requests_a_model_cannot_serve_are_one_line(world, export, plain_export, monkeypatch, capsys) -> None:
    root = world["root"]
    pair = [str(root / "l.png"), str(root / "r.png")]
    for args, words in (
        (["--model", str(plain_export), "--format", "interval"], "has no interval outputs"),
        (["--model", str(export), "--format", "interval", "--interval", "0.8"], "needs an export with that level"),
        (["--model", str(export), "--quantile", "0.8"], "needs an export holding that quantile"),
        (["--model", "sgbm", "--format", "png16,interval"], "no density"),
        (["--model", str(world["ckpt"]), "--interval", "0.8"], "add it"),
    ):
        out = root / "bad"
        rc, text = run_cli(monkeypatch, capsys, "infer", *pair, *args, "--out", str(out))
        lines = [ln for ln in text.splitlines() if ln.startswith("error")]
        assert rc == 1 and len(lines) == 1 and words in lines[0] and "Traceback" not in text, (args, text)
        assert not out.exists() or not any(out.iterdir())


def test_the_contract_names_the_interval_with_its_outputs(export) -> None:
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(export), load_external_data=False).metadata_props}
    assert meta["outputs"] == "disparity,lower,upper" and float(meta["interval"]) == pytest.approx(0.9)
    assert check_contract(meta, export)["interval"] == pytest.approx(0.9)
    for change in ({"interval": ""}, {"interval": "nan"}, {"interval": "1.5"}, {"outputs": "disparity,lower"},
                   {"outputs": "disparity", "interval": "0.9"}, {"interval_scale": "1.0"},
                   {"interval_scale": "0.5,inf"}, {"interval_scale": "0,1"}, {"risk_table": "1,2;0.5,0.4"},
                   {"risk_table": "2,1;0.1,0.2"}, {"risk_table": "1;0.1"}, {"risk_table": "1,2;0.1"},
                   {"risk_table": ",".join(["1"] * 300) + ";" + ",".join(["1"] * 300)}, {"risk_table": "1,nan;0,1"},
                   {"interval_levels": "0.5,0.4,0.5"},  # no row for the export's own level (0.9)
                   {"interval_levels": "0.5,0.6,0.5;0.9,0.5,0.7"},  # a wider level with a narrower lower tail
                   {"interval_levels": "0.9,1,1;0.5,0.5,0.5"}, {"interval_levels": "0.9,1,1;1.2,2,2"},
                   {"interval_levels": "0.9,1,inf"}, {"interval_levels": "0.9,1"}):
        with pytest.raises(ContractError):
            check_contract({**meta, **change}, export)
    good = check_contract({**meta, "interval_scale": "0.5,1.25", "risk_table": "1,2,3;0.1,0.4,0.4",
                           "interval_levels": "0.5,0.2,0.5;0.9,0.5,1.25"}, export)
    assert good["interval_scale"] == (0.5, 1.25) and good["risk_table"] == ((1.0, 2.0, 3.0), (0.1, 0.4, 0.4))
    assert good["interval_levels"] == ((0.5, 0.2, 0.5), (0.9, 0.5, 1.25)) and check_contract(meta, export)["interval_levels"] is None


def test_coverage_is_counted_as_by_hand() -> None:
    from stereorisk.evaluation.metrics import interval_coverage

    gt = np.array([[10.0, 20.0, 30.0], [40.0, 0.0, 70.0]], np.float32)  # gt 0: never scored
    lower = np.array([[9.0, 21.0, 25.0], [np.nan, 0.0, 60.0]], np.float32)
    upper = np.array([[11.0, 25.0, 29.0], [45.0, 1.0, 80.0]], np.float32)
    mask = np.array([[True, True, True], [True, True, False]])
    got = interval_coverage([{"gt": gt, "lower": lower, "upper": upper, "mask": mask}])
    # scored: 10 (inside), 20 (below 21), 30 (above 29), 40 (NaN end: a miss, neither side) -> 1 of 4
    assert got["pixels"] == 4 and got["coverage"] == pytest.approx(25.0)
    assert got["below"] == pytest.approx(25.0) and got["above"] == pytest.approx(25.0)
    assert got["mean_width"] == pytest.approx((2 + 4 + 4 + 0) / 4)
    assert got["bands"]["0-32"]["pixels"] == 3 and got["bands"]["32-64"]["coverage"] == 0.0


def test_the_reliability_points_are_counted_as_by_hand() -> None:
    from stereorisk.evaluation.confidence import fit_interval_levels, level_ratios
    from stereorisk.evaluation.metrics import level_coverage, risk_reliability

    gt = np.array([[10.0, 20.0, 30.0, 40.0], [50.0, 0.0, 60.0, 70.0]], np.float32)  # gt 0: never scored
    median = np.array([[10.5, 21.0, 27.0, 40.0], [52.0, 3.0, 60.0, 60.0]], np.float32)
    lower, upper = median - 1, median + 2  # half-widths 1 below, 2 above
    mask = np.array([[True, True, True, True], [True, True, True, False]])
    # factors 1 and 2 on each half-width: [m - 1, m + 2] then [m - 2, m + 4]
    got = level_coverage([{"median": median, "lower": lower, "upper": upper, "gt": gt, "mask": mask}],
                         [(0.5, 1.0, 1.0), (0.9, 2.0, 2.0)])
    # scored: 10 in [9.5, 12.5] / 20 in [20, 23] / 30 not in [26, 29], in [25, 31] / 40 in / 50 below [51, 54], in [50, 56] / 60 in
    assert [r["level"] for r in got] == [0.5, 0.9] and got[0]["pixels"] == 6
    assert got[0]["coverage"] == pytest.approx(100 * 4 / 6) and got[1]["coverage"] == pytest.approx(100.0)
    assert level_ratios([(0.5, 1.0, 3.0), (0.9, 2.0, 6.0)], (2.0, 6.0)) == [(0.5, 0.5, 0.5), (0.9, 1.0, 1.0)]
    risk = np.array([[0.1, 0.3, 0.6, 5.0], [np.nan, 1.0, 0.2, 9.0]], np.float32)
    bins = risk_reliability([{"pred": median, "risk": risk, "gt": gt, "mask": mask}], edges=(0.0, 0.25, 1.0))
    # the NaN risk (gt 50) is not binned; [0, 0.25): errors 0.5 (risk 0.1), 0 (risk 0.2); [0.25, 1): 1 (0.3), 3 (0.6); [1, inf): 0 (5)
    assert [(b["lo"], b["pixels"]) for b in bins] == [(0.0, 2), (0.25, 2), (1.0, 1)]
    assert bins[0]["mean_risk"] == pytest.approx(0.15) and bins[0]["mean_error"] == pytest.approx(0.25)
    assert bins[1]["mean_error"] == pytest.approx(2.0) and bins[2]["mean_risk"] == pytest.approx(5.0)
    assert sum(b["share"] for b in bins) == pytest.approx(100.0)
    # the table a calibration writes: each level's widths leave (1 - level) / 2 beyond each tail, widening with the level
    rng = np.random.default_rng(3)
    down, up = rng.exponential(1.0, 20_001), rng.exponential(2.0, 20_001)
    table = fit_interval_levels(down, up, 0.9, levels=(0.5, 0.8, 0.95))
    assert [r[0] for r in table] == [0.5, 0.8, 0.9, 0.95]
    for level, lo, hi in table:
        assert lo == pytest.approx(-np.log((1 - level) / 2), rel=0.05) and hi == pytest.approx(-2 * np.log((1 - level) / 2), rel=0.05)


def test_the_conformal_widths_leave_the_stated_share_outside_each_tail() -> None:
    from stereorisk.evaluation.confidence import fit_interval_scale

    rng = np.random.default_rng(9)
    down, up = rng.exponential(2.0, 10_001).astype(np.float32), rng.exponential(0.5, 10_001).astype(np.float32)
    lo, hi = fit_interval_scale(down, up, 0.9)
    for scores, s in ((down, lo), (up, hi)):
        beyond = float(np.mean(scores > s))
        assert beyond <= 0.05 and float(np.mean(scores > s * (1 - 1e-4))) > 0.05 - 2 / scores.size  # the smallest such width
    assert lo == pytest.approx(2.0 * np.log(20), rel=0.05) and hi == pytest.approx(0.5 * np.log(20), rel=0.05)


def test_a_calibrated_interval_covers_its_level_on_held_out_scenes(world, tmp_path) -> None:
    from stereorisk.evaluation.calibrate import calibrate_interval
    from stereorisk.evaluation.evaluate import evaluate, open_dataset
    from stereorisk.nn.official import load_network

    model, _ = load_network(world["ckpt"])
    model.configure_head(iters=11)
    fit = calibrate_interval(model, 0.9, scenes=12, seed=123, size=(64, 128))
    assert fit["calibrated_coverage_on_fit"] == pytest.approx(90.0, abs=0.5)
    pred = Predictor(model, interval=0.9, info={"interval_scales": {0.9: tuple(fit["interval_scale"])}})
    assert pred.info["interval_calibrated"]
    held_out = open_dataset("synthetic", None, limit=12, seed=456, size=(64, 128), max_disp=float(model.cfg.max_disp))
    got = evaluate("synthetic", held_out, predictor=pred, max_disp=float(model.cfg.max_disp))["interval"]
    raw = evaluate("synthetic", held_out, predictor=Predictor(model, interval=0.9),
                   max_disp=float(model.cfg.max_disp))["interval"]
    assert not raw["calibrated"] and got["calibrated"]
    assert abs(got["all"]["coverage"] - 90.0) < abs(raw["all"]["coverage"] - 90.0)
    assert 80.0 <= got["all"]["coverage"] <= 97.0, got["all"]


def test_isotonic_matches_scipys_pool_adjacent_violators() -> None:
    from scipy.optimize import isotonic_regression

    from stereorisk.evaluation.confidence import isotonic

    rng = np.random.default_rng(10)
    for n in (1, 2, 7, 200):
        y, w = rng.normal(0, 1, n) + np.linspace(0, 2, n), rng.uniform(0.1, 3.0, n)
        assert np.allclose(isotonic(y, w), isotonic_regression(y, weights=w).x, atol=1e-9)


def test_the_risk_table_maps_raw_risk_to_the_expected_error() -> None:
    from stereorisk.evaluation.confidence import apply_risk_table, fit_risk_table

    rng = np.random.default_rng(11)
    raw = rng.uniform(1.0, 3.0, 200_000)  # a floor at 1 px, as the kernel's own spread makes it
    err = rng.exponential(0.2 * (raw - 1.0) ** 2 + 0.05)  # expected |error| 0.05 px at the floor
    table = fit_risk_table(raw, err)
    assert np.all(np.diff(table[0]) > 0) and np.all(np.diff(table[1]) >= 0)
    probe = np.array([1.1, 1.5, 2.0, 2.5, 2.9])
    assert np.allclose(apply_risk_table(probe, table), 0.2 * (probe - 1.0) ** 2 + 0.05, atol=0.03)
    # what --max-risk T keeps is what it says: pixels whose mapped risk is <= T have mean error <= T
    mapped = apply_risk_table(raw, table)
    for t in (0.1, 0.3, 0.5):
        kept = mapped <= t
        assert kept.any() and err[kept].mean() <= t


def test_a_predictor_applies_the_risk_table_in_place_of_the_scale() -> None:
    disp = np.full((1, 32, 32), 5.0, np.float32)
    risk = np.linspace(0.0, 4.0, 32 * 32, dtype=np.float32).reshape(1, 32, 32)
    table = ((1.0, 2.0, 3.0), (0.2, 0.5, 2.5))
    pred = Predictor(lambda l, r: (disp, risk), risk=True, info={"risk_table": table, "risk_scale": 9.0})
    got = pred.predict(np.zeros((32, 32, 3), np.uint8), np.zeros((32, 32, 3), np.uint8))[1]
    assert np.allclose(got, np.interp(risk[0], table[0], table[1]))
    assert got.min() == pytest.approx(0.2) and got.max() == pytest.approx(2.5)


def _read_ply_with_uncertainty(path: Path) -> np.ndarray:
    """An independent reader of the binary PLY: its header names the fields, numpy decodes the records."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    props = [ln.split()[2] for ln in header if ln.startswith("property")]
    assert props == ["x", "y", "z", "red", "green", "blue", "uncertainty"], props
    n = int(next(ln.split()[2] for ln in header if ln.startswith("element vertex")))
    rec = np.frombuffer(data[end:], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"),
                                           ("b", "u1"), ("u", "<f4")])
    assert len(rec) == n
    return rec


def test_depth_with_error_bars(world, monkeypatch, capsys) -> None:
    root = world["root"]
    f, baseline_mm = 80.0, 120.0
    (root / "calib.txt").write_text(f"cam0=[{f} 0 47.5; 0 {f} 31.5; 0 0 1]\ncam1=[{f} 0 47.5; 0 {f} 31.5; 0 0 1]\n"
                                    f"doffs=0\nbaseline={baseline_mm}\nwidth=96\nheight=64\nndisp=64\n")
    common = ["infer", str(root / "l.png"), str(root / "r.png"), "--model", str(world["ckpt"]), "--calib",
              str(root / "calib.txt"), "--interval", "0.8"]
    rc, text = run_cli(monkeypatch, capsys, *common, "--format", "pfm,interval,depth,ply", "--out", str(root / "d1"))
    assert rc == 0, text
    read = lambda name: cv2.imread(str(root / "d1" / f"l_{name}.pfm"), cv2.IMREAD_UNCHANGED)  # noqa: E731
    lower, upper, near, far = read("lower"), read("upper"), read("depth_lower"), read("depth_upper")
    fb = f * baseline_mm / 1000.0  # depth (m) = f * baseline / disparity
    with np.errstate(divide="ignore"):
        assert np.allclose(near, fb / upper, rtol=1e-5, equal_nan=True)
        assert np.allclose(far, np.where(lower > 0, fb / lower, np.nan), rtol=1e-5, equal_nan=True)
    rec = _read_ply_with_uncertainty(root / "d1" / "l.ply")
    finite = np.isfinite(far) & np.isfinite(near) & (fb / read("disp") <= 100.0)
    assert len(rec) == int(finite.sum())
    # each point's uncertainty is its pixel's far - near (points come in row-major pixel order)
    assert np.allclose(np.sort(rec["u"]), np.sort((far - near)[finite]), rtol=1e-4)
    # --max-depth-uncertainty 0.5: only points whose interval is at most half their depth
    rc, text = run_cli(monkeypatch, capsys, *common, "--format", "interval,ply", "--max-depth-uncertainty", "0.5",
                       "--out", str(root / "d2"))
    assert rc == 0, text
    kept = _read_ply_with_uncertainty(root / "d2" / "l.ply")
    assert np.all(kept["u"] <= 0.5 * kept["z"] * (1 + 1e-5))
    assert len(kept) == int((finite & ((far - near) <= 0.5 * fb / read("disp"))).sum())
    rc, text = run_cli(monkeypatch, capsys, *common[:-2], "--format", "ply", "--max-depth-uncertainty", "0.5",
                       "--out", str(root / "d3"))
    assert rc == 1 and "add --format ply,interval" in text


def test_what_max_risk_keeps_is_counted_as_by_hand() -> None:
    from stereorisk.evaluation.confidence import image_entry, summarise

    err = np.array([0.1, 0.5, 2.0, 3.0], np.float32)
    risk = np.array([0.4, 0.9, 1.5, 5.0], np.float32)
    kept = summarise([image_entry(err, risk)])["max_risk"]
    assert kept["0.5"] == {"density": 25.0, "EPE": pytest.approx(0.1)}
    assert kept["1"]["density"] == 50.0 and kept["1"]["EPE"] == pytest.approx(0.3)
    assert kept["2"]["density"] == 75.0 and kept["2"]["EPE"] == pytest.approx(2.6 / 3)
    assert kept["3"] == kept["2"]


def test_calibrations_travel_in_the_export_and_the_weights(world, monkeypatch, capsys) -> None:
    from stereorisk.export import read_metadata

    out = world["root"] / "calibrated"
    rc, text = run_cli(monkeypatch, capsys, "export", "--onnx", "--dynamic", "--weights", "--risk", "--interval", "0.9",
                       "--calibrate-interval", "2", "--calibrate-risk", "2", "--checkpoint", str(world["ckpt"]),
                       "--out", str(out), "--height", "64", "--width", "128")
    assert rc == 0 and "interval calibration on 2 synthetic scenes" in text and "risk table:" in text, text
    meta = read_metadata(out.with_suffix(".onnx"))
    widths = tuple(float(s) for s in meta["interval_scale"].split(","))
    levels = [tuple(float(v) for v in row.split(",")) for row in meta["interval_levels"].split(";")]
    assert [r[0] for r in levels] == [0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99] and levels[4][1:] == pytest.approx(widths)
    from_onnx = Predictor.from_path(out.with_suffix(".onnx"), risk=True, interval="auto")
    from_pt = Predictor.from_path(out.with_suffix(".pt"), risk=True, interval=0.9)  # weights_only loading
    assert from_onnx.interval_scale == pytest.approx(widths) and from_pt.interval_scale == pytest.approx(widths)
    assert np.allclose(from_pt.info["risk_table"], from_onnx.info["risk_table"])
    assert np.allclose(from_pt.info["interval_levels"], levels) and np.allclose(from_onnx.info["interval_levels"], levels)
    a, b = (p.predict_maps(world["left"], world["right"]) for p in (from_onnx, from_pt))
    raw = Predictor.from_path(world["ckpt"], interval=0.9).predict_maps(world["left"], world["right"])
    for name in ("disparity", "risk", "lower", "upper"):
        assert np.abs(a[name] - b[name]).max() < 0.05, name
    # the calibrated ends are the raw ones with each tail's width scaled around the median
    m = raw["disparity"]
    assert np.allclose(b["lower"], m - widths[0] * (m - raw["lower"]), atol=1e-3)
    assert np.allclose(b["upper"], m + widths[1] * (raw["upper"] - m), atol=1e-3)
    # another level of the table: the same raw maps with that level's widths, and its quantiles
    _, lo9, hi9 = levels[4]
    _, lo8, hi8 = levels[3]
    at8 = Predictor.from_path(out.with_suffix(".onnx"), interval=0.8).predict_maps(world["left"], world["right"])
    d = a["disparity"]
    assert at8["lower"] == pytest.approx(d - lo8 / lo9 * (d - a["lower"]), abs=1e-3)
    assert at8["upper"] == pytest.approx(d + hi8 / hi9 * (a["upper"] - d), abs=1e-3)
    q = Predictor.from_path(out.with_suffix(".onnx"), quantile=0.1).predict_maps(world["left"], world["right"])
    assert q["disparity"] == pytest.approx(at8["lower"], abs=1e-5)
    with pytest.raises(ValueError, match="it serves 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99"):
        Predictor.from_path(out.with_suffix(".onnx"), interval=0.85)
    # eval's reliability diagram: the table's levels scored on other scenes, the export's own among them
    js, plots = world["root"] / "reliability.json", world["root"] / "reliability_plots"
    rc, text = run_cli(monkeypatch, capsys, "eval", "synthetic", "--model", str(out.with_suffix(".onnx")), "--interval", "0.9",
                       "--limit", "2", "--size", "64x128", "--json", str(js), "--plots", str(plots))
    assert rc == 0 and "stated level -> ground truth inside" in text, text
    cover = json.loads(js.read_text())["interval"]
    assert [r["level"] for r in cover["levels"]] == [r[0] for r in levels]
    assert cover["levels"][4]["coverage"] == pytest.approx(cover["all"]["coverage"], abs=0.05)  # 0.9: the export's own
    shares = [r["coverage"] for r in cover["levels"]]
    assert shares == sorted(shares) and shares[0] < shares[-1]
    png = cv2.imread(str(plots / "reliability_synthetic.png"))
    assert png is not None and png.shape[1] > 2 * png.shape[0]  # two panels side by side: levels, risk


def test_every_map_comes_from_one_run_of_the_model(world, export, monkeypatch) -> None:
    import onnxruntime as ort

    runs = []
    real = ort.InferenceSession.run
    monkeypatch.setattr(ort.InferenceSession, "run", lambda self, *a, **k: runs.append(a[0]) or real(self, *a, **k))
    maps = Predictor.from_path(export, interval="auto", risk=False).predict_maps(world["left"], world["right"])
    assert set(maps) == {"disparity", "lower", "upper"} and len(runs) == 1, runs


def _wiggly_errors(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Raw risks whose expected |error| rises overall but falls over a middle stretch (2-2.6 px):
    the isotonic fit pools that stretch into one block, as it pooled 21 of the second shipped
    model's 64 bins."""
    rng = np.random.default_rng(seed)
    raw = rng.gamma(2.0, 1.2, n) + 0.5
    mean = 0.3 * raw + np.where((raw > 2.0) & (raw < 2.6), 1.5 - 1.2 * (raw - 2.0), 0.0)
    return raw, rng.exponential(mean)


def test_the_risk_table_is_strictly_increasing_so_the_calibrated_risk_keeps_the_ranking() -> None:
    from stereorisk.evaluation.confidence import apply_risk_table, fit_risk_table, isotonic
    from stereorisk.runtime.contract import risk_table_ok

    raw, err = _wiggly_errors(300_000, 12)
    table = fit_risk_table(raw, err)
    assert risk_table_ok(table)
    assert np.all(np.diff(table[0]) > 0) and np.all(np.diff(table[1]) > 0)
    # the step function it replaces: the same bins' isotonic fit has a long run of one value
    order = np.argsort(raw)
    step = isotonic(np.array([err[b].mean() for b in np.array_split(order, 64)]), np.ones(64))
    assert np.max(np.unique(step, return_counts=True)[1]) >= 5
    mapped = apply_risk_table(raw, table)
    # the ranking is the raw risk's: the map rises wherever the raw risk does (float64; the float32
    # maps round neighbours 1e-5 px apart together, which the 2 % rule below bounds)
    distinct = np.unique(raw)
    assert np.all(np.diff(np.interp(distinct, *table)) > 0)
    # no single calibrated value holds more than 2 % of the pixels, the end blocks included
    assert np.max(np.unique(mapped, return_counts=True)[1]) / mapped.size < 0.02
    # the ends continue the end slopes: beyond the largest raw risk seen, still rising
    above = apply_risk_table(np.array([raw.max(), raw.max() * 1.5]), table)
    assert above[1] > above[0]


def test_the_calibrated_risk_is_the_mean_error_per_decile_on_fresh_pixels() -> None:
    """Fit on one draw, measure on another (held out): in every decile of risk the mean calibrated
    risk is within 15 % of the mean |error| (the issue's rule), and what --max-risk T keeps has an
    error that grows with T."""
    from stereorisk.evaluation.confidence import apply_risk_table, fit_risk_table

    def draw(seed: int) -> tuple[np.ndarray, np.ndarray]:  # a curved, heavy-tailed truth, rising in the raw risk
        rng = np.random.default_rng(seed)
        raw = rng.gamma(2.0, 1.2, 300_000) + 0.5
        return raw, rng.exponential(0.05 * raw ** 2 + 0.1)

    table = fit_risk_table(*draw(13))
    raw, err = draw(14)
    mapped = apply_risk_table(raw, table)
    for part in np.array_split(np.argsort(mapped, kind="stable"), 10):
        assert mapped[part].mean() == pytest.approx(err[part].mean(), rel=0.15)
    kept = [err[mapped <= t].mean() for t in (0.5, 1.0, 2.0, 3.0)]
    assert all(a < b for a, b in zip(kept, kept[1:])), kept


def test_the_calibration_moved_and_its_old_path_warns() -> None:
    from stereorisk.evaluation import calibrate as moved

    with pytest.warns(DeprecationWarning, match="moved to stereorisk.evaluation.calibrate"):
        from stereorisk.evaluation.evaluate import calibrate_interval
    assert calibrate_interval is moved.calibrate_interval
