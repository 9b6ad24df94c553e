"""The risk map as a confidence: sparsification against a brute-force reference, AUSE/AURG in
`eval` (also from saved maps), the calibrated risk_scale through export and the runtime, and
`infer --max-risk` sparse maps decoded by OpenCV."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from stereorisk.evaluation import confidence
from stereorisk.cli.app import app
from stereorisk.runtime import ContractError, check_contract
from tests.fixtures import tiny_checkpoint


def _kept_epe_brute(err: list[float], risk: list[float], f: float) -> float:
    """Remove round(f * n) pixels with the highest risk (ties: first in raster order), mean of the rest."""
    n = len(err)
    order = sorted(range(n), key=lambda i: (-risk[i], i))
    gone = set(order[:min(int(round(f * n)), n - 1)])
    kept = [err[i] for i in range(n) if i not in gone]
    return sum(kept) / len(kept)


def test_sparsification_matches_a_brute_force_reference() -> None:
    rng = np.random.default_rng(0)
    err = rng.gamma(1.5, 2.0, 137)
    risk = err * rng.uniform(0.5, 1.5, 137) + rng.uniform(0, 1, 137)  # a noisy but useful ranking
    risk[5] = np.nan  # non-finite risk: removed first
    out = confidence.sparsification(err, risk)
    ref_risk = [_kept_epe_brute(list(err), [np.inf if np.isnan(r) else r for r in risk], f) for f in confidence.FRACTIONS]
    ref_oracle = [_kept_epe_brute(list(err), list(err), f) for f in confidence.FRACTIONS]
    np.testing.assert_allclose(out["risk"], ref_risk, rtol=1e-12)
    np.testing.assert_allclose(out["oracle"], ref_oracle, rtol=1e-12)
    assert np.allclose(out["random"], err.mean())
    # trapezoid areas over f = 0 .. 0.95, by hand
    x = list(confidence.FRACTIONS)
    area = lambda y: sum((x[i + 1] - x[i]) * (y[i] + y[i + 1]) / 2 for i in range(len(x) - 1))  # noqa: E731
    assert out["ause"] == pytest.approx(area(np.subtract(ref_risk, ref_oracle)), rel=1e-9)
    assert out["aurg"] == pytest.approx(area(err.mean() - np.asarray(ref_risk)), rel=1e-9)
    assert out["ause"] > 0 and out["aurg"] > 0


def test_perfect_and_reversed_rankings() -> None:
    err = np.arange(1.0, 41.0)
    perfect = confidence.sparsification(err, err * 3.0)  # any increasing function of the error
    assert perfect["ause"] == pytest.approx(0.0, abs=1e-12)
    assert perfect["aurg"] > 0
    worst = confidence.sparsification(err, -err)
    assert worst["aurg"] < 0 and worst["ause"] > perfect["ause"]
    with pytest.raises(ValueError):
        confidence.sparsification(np.ones(3), np.ones(4))


def test_risk_scale_fit() -> None:
    assert confidence.fit_risk_scale(30.0, 10.0) == 3.0
    for bad in ((1.0, 0.0), (float("nan"), 1.0), (1.0, float("inf"))):
        with pytest.raises(ValueError):
            confidence.fit_risk_scale(*bad)


@pytest.mark.parametrize("raw", ["nan", "-1", "0", "1e9", "x"])
def test_contract_refuses_bad_risk_scales(raw: str) -> None:
    from stereorisk.runtime import contract_metadata

    meta = contract_metadata(config={}, head="risk", solver="bisect", kernel="laplacian", sigma=1.1, max_disp=64.0,
                             iters=11, precision="fp32", outputs=("disparity", "risk"), input_dtype="float32",
                             dynamic=True, size=None, package_version="0")
    assert check_contract(meta, "m.onnx")["risk_scale"] == 1.0
    with pytest.raises(ContractError, match="risk_scale"):
        check_contract({**meta, "risk_scale": raw}, "m.onnx")


@pytest.mark.parametrize("bad", [float("nan"), -2.0, 0.0, 1e9, "3"])
def test_checkpoint_with_a_bad_risk_scale_is_refused(tmp_path: Path, bad) -> None:
    import torch

    from stereorisk.nn.checkpoint import save_checkpoint
    from stereorisk.runtime.predict import Predictor

    ckpt = torch.load(tiny_checkpoint(tmp_path / "t.pt"), weights_only=True)
    path = save_checkpoint(tmp_path / "bad.pt", {**{k: v for k, v in ckpt.items() if k not in ("format", "format_version")},
                                                 "risk_scale": bad})
    with pytest.raises(ValueError, match="risk_scale"):
        Predictor.from_path(path, risk=True)


def _synthetic_predictions(tmp: Path, n: int = 3) -> tuple[Path, list]:
    """Saved maps for the synthetic eval set: disparity = GT + noise, risk = the true |error|."""
    from stereorisk.evaluation.evaluate import open_dataset
    from stereorisk.io import write_pfm

    ds = open_dataset("synthetic", None, limit=n, size=(64, 128), max_disp=32.0)
    rng = np.random.default_rng(1)
    folder = tmp / "pred"
    folder.mkdir()
    for i in range(n):
        s = ds[i]
        gt = np.where(s["valid"], s["disp"], 0).astype(np.float32)
        pred = gt + rng.normal(0, 1.5, gt.shape).astype(np.float32)
        write_pfm(folder / f"{s['name']}.pfm", pred)
        write_pfm(folder / f"{s['name']}_risk.pfm", np.abs(pred - gt))
    return folder, ds


def test_eval_scores_saved_risk_maps_against_the_oracle(tmp_path: Path) -> None:
    folder, _ = _synthetic_predictions(tmp_path)
    js = tmp_path / "e.json"
    r = CliRunner().invoke(app, ["eval", "synthetic", "--predictions", str(folder), "--limit", "3", "--size", "64x128",
                                 "--gt-max", "32", "--json", str(js), "--plots", str(tmp_path / "plots")])
    assert r.exit_code == 0, (r.output, r.exception)
    conf = json.loads(js.read_text())["confidence"]
    # a risk map equal to the true error ranks exactly like the oracle
    assert conf["ause"] == pytest.approx(0.0, abs=1e-9) and conf["aurg"] > 0.5
    np.testing.assert_allclose(conf["risk"], conf["oracle"], rtol=1e-9)
    assert conf["mean_risk_px"] == pytest.approx(conf["mean_error_px"], rel=1e-6)
    png = cv2.imread(str(tmp_path / "plots" / "sparsification_synthetic.png"))
    assert png is not None and png.shape[0] > 200 and png.shape[1] > 300
    # a risk equal to the error is calibrated in every bin of the reliability diagram
    assert len(conf["reliability"]) >= 3 and sum(b["share"] for b in conf["reliability"]) == pytest.approx(100.0)
    for b in conf["reliability"]:
        assert b["mean_risk"] == pytest.approx(b["mean_error"], rel=1e-6) and b["lo"] <= b["mean_risk"] <= (b["hi"] or np.inf)
    png = cv2.imread(str(tmp_path / "plots" / "reliability_synthetic.png"))
    assert png is not None and png.shape[0] > 200 and png.shape[1] > 300
    assert "AUSE" in r.output and "AURG" in r.output
    again = CliRunner().invoke(app, ["eval", "synthetic", "--predictions", str(folder), "--limit", "3", "--size",
                                     "64x128", "--plots", str(tmp_path / "plots")])
    assert again.exit_code == 1 and "exists already" in str(again.exception)  # never overwritten without --force


def test_eval_with_a_checkpoint_reports_confidence_and_sgbm_has_none(ckpt: Path, tmp_path: Path) -> None:
    js = tmp_path / "e.json"
    r = CliRunner().invoke(app, ["eval", "synthetic", "--model", str(ckpt), "--limit", "2", "--size", "64x128",
                                 "--gt-max", "32", "--json", str(js)])
    assert r.exit_code == 0, (r.output, r.exception)
    conf = json.loads(js.read_text())["confidence"]
    assert conf["images"] == 2 and conf["ause"] >= 0 and len(conf["risk"]) == len(confidence.FRACTIONS)
    assert "uncalibrated" in r.output
    bad = CliRunner().invoke(app, ["eval", "synthetic", "--model", "sgbm", "--limit", "1", "--size", "64x128",
                                   "--plots", str(tmp_path / "p")])
    assert bad.exit_code == 1 and "no risk map" in str(bad.exception)


def test_calibrated_export_maps_the_risk_in_every_runtime(ckpt: Path, tmp_path: Path) -> None:
    from stereorisk.export import read_metadata
    from stereorisk.runtime.predict import Predictor

    out = tmp_path / "m"
    r = CliRunner().invoke(app, ["export", "--onnx", "--weights", "--risk", "--dynamic", "--calibrate-risk", "3",
                                 "--checkpoint", str(ckpt), "--out", str(out), "--height", "64", "--width", "128"])
    assert r.exit_code == 0, (r.output, r.exception)
    meta = read_metadata(out.with_suffix(".onnx"))
    scale = float(meta["risk_scale"])
    assert 0 < scale < 1000 and f"risk_scale {scale:.3f}" in r.output and "risk table:" in r.output
    table = [[float(v) for v in row.split(",")] for row in meta["risk_table"].split(";")]
    left = np.random.default_rng(2).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    right = np.roll(left, -3, axis=1)
    _, raw = Predictor.from_path(ckpt, risk=True).predict(left, right)
    for model in (out.with_suffix(".onnx"), out.with_suffix(".pt")):
        _, cal = Predictor.from_path(model, risk=True).predict(left, right)
        np.testing.assert_allclose(cal, np.interp(raw, *table), rtol=2e-3, atol=2e-3)
    # the fit's promise, re-measured by eval on the calibration scenes (synthetic scenes and as many
    # photo pairs): pooled over both, mean risk = mean |error| (isotonic regression keeps each pooled
    # block's mean; interpolating between block centres moves it a little)
    seed = confidence.CALIBRATION_SEED
    sums = {"risk": 0.0, "error": 0.0, "pixels": 0}
    for name in ("synthetic", "photopairs"):
        js = tmp_path / f"cal-{name}.json"
        r = CliRunner().invoke(app, ["eval", name, "--model", str(out.with_suffix(".pt")), "--limit", "3",
                                     "--seed", str(seed), "--size", "256x512", "--gt-max", "64", "--json", str(js)])
        assert r.exit_code == 0, (r.output, r.exception)
        conf = json.loads(js.read_text())["confidence"]
        sums["risk"] += conf["mean_risk_px"] * conf["pixels"]
        sums["error"] += conf["mean_error_px"] * conf["pixels"]
        sums["pixels"] += conf["pixels"]
    assert sums["risk"] / sums["pixels"] == pytest.approx(sums["error"] / sums["pixels"], rel=0.05)


def test_infer_max_risk_writes_sparse_maps(ckpt: Path, tmp_path: Path) -> None:
    from stereorisk.io import read_pfm

    rng = np.random.default_rng(3)
    left = rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
    for side, img in (("l.png", left), ("r.png", np.roll(left, -4, axis=1))):
        cv2.imwrite(str(tmp_path / side), img)
    out = tmp_path / "out"
    _, risk_full = __import__("stereorisk.runtime.predict", fromlist=["Predictor"]).Predictor.from_path(ckpt, risk=True).predict(
        cv2.cvtColor(left, cv2.COLOR_BGR2RGB), cv2.cvtColor(np.roll(left, -4, axis=1), cv2.COLOR_BGR2RGB))
    t = float(np.median(risk_full))
    r = CliRunner().invoke(app, ["infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", str(ckpt),
                                 "--out", str(out), "--format", "png16,pfm,risk", "--max-risk", str(t)])
    assert r.exit_code == 0, (r.output, r.exception)
    risk = read_pfm(out / "l_risk.pfm")
    png = cv2.imread(str(out / "l_disp.png"), cv2.IMREAD_UNCHANGED)
    pfm = cv2.imread(str(out / "l_disp.pfm"), cv2.IMREAD_UNCHANGED)
    drop = risk > t
    assert png.dtype == np.uint16 and 0.2 < drop.mean() < 0.8
    assert (png[drop] == 0).all() and (png[~drop] > 0).all()
    assert np.isnan(pfm[drop]).all() and np.isfinite(pfm[~drop]).all()
    density = float(re.search(r"density ([0-9.]+) %", r.output).group(1))
    assert density == pytest.approx(100 * (~drop).mean(), abs=0.06)
    color = cv2.imread(str(out / "l_risk_color.png"))  # BGR
    assert color.shape == (64, 128, 3)
    lo, hi = np.unravel_index(np.argmin(risk), risk.shape), np.unravel_index(np.argmax(risk), risk.shape)
    assert int(color[hi].sum()) > int(color[lo].sum())  # inferno: brighter for higher risk
    bad = CliRunner().invoke(app, ["infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "sgbm",
                                   "--out", str(tmp_path / "o2"), "--max-risk", "1"])
    assert bad.exit_code == 1 and "no risk map" in str(bad.exception)
