"""The maintainers' scripts in training/: the model card is assembled from real `stereorisk eval` runs;
the learning curves are read back from TensorBoard logs as the run wrote them."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from tests import fixtures

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str = "model_card"):
    spec = importlib.util.spec_from_file_location(name, ROOT / f"training/{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_card_rows_match_the_library_on_the_same_scenes(tmp_path: Path, capsys) -> None:
    from stereorisk.evaluation import metrics
    from stereorisk.data import SyntheticStereo
    from stereorisk.runtime.sgbm import SGBM

    mc = _script()
    ckpt = fixtures.tiny_checkpoint(tmp_path / "tiny.pt")
    out = tmp_path / "card.json"
    keep = tmp_path / "rows"
    mc.main(["--checkpoint", str(ckpt), "--out", str(out), "--scenes", "2", "--size", "64x128", "--cpu-hours", "1.5",
             "--rows", str(keep)])
    card = json.loads(out.read_text())
    assert card["range_px"] == [0.0, 64.0]  # the tiny preset's grid (64 px); the fixture's recipe does not name it
    assert sorted(p.name for p in keep.iterdir()) == ["expectation.json", "risk-adaptive.json", "risk.json", "sgbm.json"]
    rows = card["eval"]["rows"]
    assert list(rows) == ["risk", "risk-adaptive", "expectation", "sgbm"]
    assert card["training"] == {"cpu_hours": 1.5} and card["files"] == {"checkpoint": "tiny.pt"}
    assert "iterations" in rows["risk-adaptive"] and "confidence" in rows["risk"] and "confidence" not in rows["sgbm"]
    # The SGBM row, recomputed here through the library directly (not through the CLI).
    ds = SyntheticStereo(2, seed=mc.CARD_SEED, height=64, width=128, max_disp=192.0)
    sgbm, band_samples, pix, own = SGBM(), [], [], []
    for i in range(2):
        s = ds[i]
        pred = sgbm(s["left"], s["right"])
        band_samples.append({"pred": pred, "gt": s["disp"], "mask": s["valid"] & s["noc"]})
        own.append({"pred": pred, "gt": s["disp"], "mask": s["valid"], "matched": sgbm.last_matched})
        pix.append({"pred": pred, "gt": np.where(s["valid"], s["disp"], np.inf), "noc": s["noc"]})
    want_bands = metrics.by_disparity_band(band_samples)
    want = metrics.synthetic(pix)["metrics"]
    got = rows["sgbm"]
    assert got["metrics"]["all"]["EPE"] == pytest.approx(want["all"]["EPE"], rel=1e-6)
    assert got["metrics"]["noc"]["bad-3"] == pytest.approx(want["noc"]["bad-3"], rel=1e-6)
    assert set(got["bands"]) == {"all", "noc"} and set(got["bands"]["noc"]) == set(want_bands)
    for b, m in want_bands.items():
        assert got["bands"]["noc"][b]["EPE"] == pytest.approx(m["EPE"], rel=1e-6) and got["bands"]["noc"][b]["pixels"] == m["pixels"]
    want_own = metrics.own_matches(own)
    assert got["own_matches"]["density"] == pytest.approx(want_own["density"]) and "own_matches" not in rows["risk"]
    assert got["own_matches"]["EPE"] == pytest.approx(want_own["EPE"], rel=1e-6)
    assert card["risk"]["held_out"]["mean_error_px"] == pytest.approx(rows["risk"]["confidence"]["mean_error_px"])
    assert rows["risk"]["command"].startswith("stereorisk eval synthetic --seed 2026 --limit 2 --size 64x128 --model ")
    assert rows["risk"]["command"].endswith("--interval 0.9") and card["interval"]["held_out"]["all"]["pixels"] > 0
    assert set(card["risk"]["held_out"]["max_risk"]) == {"0.5", "1", "2", "3"}
    table = capsys.readouterr().out
    assert all(r["label"] in table for r in rows.values()) and "by ground-truth disparity" in table
    assert f"cover {want_own['density']:.1f} % of the scored pixels" in table
    # A rerun reuses the rows measured before (a planted value shows it), and measures a row anew
    # when its command changes (another scene count).
    saved = json.loads((keep / "sgbm.json").read_text())
    saved["metrics"]["all"]["EPE"] = 123.0
    (keep / "sgbm.json").write_text(json.dumps(saved))
    mc.main(["--checkpoint", str(ckpt), "--out", str(out), "--scenes", "2", "--size", "64x128", "--rows", str(keep), "--force"])
    assert json.loads(out.read_text())["eval"]["rows"]["sgbm"]["metrics"]["all"]["EPE"] == 123.0
    mc.main(["--checkpoint", str(ckpt), "--out", str(out), "--scenes", "1", "--size", "64x128", "--rows", str(keep), "--force"])
    assert json.loads(out.read_text())["eval"]["rows"]["sgbm"]["metrics"]["all"]["EPE"] != 123.0
    with pytest.raises(SystemExit, match="exists already"):  # never replaces a card unasked
        mc.main(["--checkpoint", str(ckpt), "--out", str(out), "--scenes", "1", "--size", "64x128"])


def test_curves_of_a_resumed_run(tmp_path: Path, capsys) -> None:
    """Two segments; the second repeats steps 30-40 after a stop: its values win, and the training
    means cover the steps after the previous validation only."""
    from torch.utils.tensorboard import SummaryWriter

    def segment(stamp: int, steps, epe, vals):
        w = SummaryWriter(str(tmp_path / f"seg{stamp}"))
        for s in steps:  # 30 s between logged steps (wall time from the segment's stamp)
            w.add_scalar("train/epe", epe(s), s, walltime=stamp + 3 * s)
            w.add_scalar("train/lr", 1e-3, s, walltime=stamp + 3 * s)
        for s, (v, b) in vals.items():
            w.add_scalar("val/epe", v, s)
            w.add_scalar("val/bad3", b, s)
        w.close()
        f = next((tmp_path / f"seg{stamp}").glob("events.out.tfevents.*"))
        parts = f.name.split(".")
        parts[3] = str(stamp)  # the time in the name orders the segments (written in the same second here)
        f.rename(tmp_path / ".".join(parts))

    segment(1000, range(10, 50, 10), lambda s: 10.0, {20: (9.0, 50.0), 40: (8.0, 40.0)})
    segment(2000, range(30, 70, 10), lambda s: 2.0 * s / 10, {40: (7.0, 30.0), 60: (5.0, 20.0)})
    mod = _script("curves")
    csv_path, png = tmp_path / "c.csv", tmp_path / "c.png"
    mod.main([str(tmp_path), "--csv", str(csv_path), "--png", str(png)])
    rows = mod.curve(mod.read_scalars(mod.read_events(tmp_path)))
    assert [r["step"] for r in rows] == [20, 40, 60]
    assert rows[0]["val_epe"] == 9.0 and rows[1]["val_epe"] == 7.0 and rows[1]["val_bad3"] == 30.0
    assert rows[0]["train_epe"] == pytest.approx(10.0)          # steps 10, 20 of the first segment
    assert rows[1]["train_epe"] == pytest.approx((6.0 + 8.0) / 2)  # 30, 40 from the second (they replaced the first's)
    assert rows[2]["train_epe"] == pytest.approx((10.0 + 12.0) / 2)
    out = capsys.readouterr().out
    assert "| 60 | 5.00 | 20.00 | 11.00 |" in out
    # steps 10-20 of the first segment (30 s; its 30-40 were replaced), 30-60 of the second (90 s);
    # the 1030 s jump from step 20 to the second segment's 30 is a stop, left out
    assert mod.training_hours(mod.read_events(tmp_path)) == pytest.approx(120 / 3600)
    assert "training wall time 0.03 h (at most 0.1 core-hours on 2 cores" in out
    assert csv_path.read_text().splitlines()[0] == "step,val_epe,val_bad3,train_epe,lr"
    import cv2

    assert cv2.imread(str(png)) is not None
