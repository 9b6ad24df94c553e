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
    assert card["name"] == f"stereorisk {ckpt.stem} model"  # the name `--model` takes (default, fast)
    assert card["range_px"] == [0.0, 64.0]  # the tiny preset's grid (64 px); the fixture's recipe does not name it
    assert sorted(p.name for p in keep.iterdir()) == ["expectation.json", "photopairs-risk.json", "photopairs-sgbm.json",
                                                      "risk-adaptive.json", "risk.json", "sgbm.json"]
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
    # The photo pairs' SGBM row, recomputed the same way on the library's photo pairs.
    from stereorisk.data.photopairs import PhotoStereo

    photo = PhotoStereo(2, seed=mc.CARD_SEED, height=64, width=128, max_disp=192.0)
    pix_photo = []
    for i in range(2):
        s = photo[i]
        pix_photo.append({"pred": sgbm(s["left"], s["right"]), "gt": np.where(s["valid"], s["disp"], np.inf), "noc": s["noc"]})
    got_photo = card["eval_photopairs"]["rows"]
    assert list(got_photo) == ["risk", "sgbm"] and card["eval_photopairs"]["dataset"] == "photopairs"
    assert got_photo["sgbm"]["metrics"]["all"]["EPE"] == pytest.approx(metrics.synthetic(pix_photo)["metrics"]["all"]["EPE"], rel=1e-6)
    assert got_photo["risk"]["command"].startswith("stereorisk eval photopairs --seed 2026 --limit 2 --size 64x128 --model ")
    assert card["trained_on"] == mc.TRAINED_ON and "real" not in card  # the fixture's recipe has no photo pairs
    want_own = metrics.own_matches(own)
    assert got["own_matches"]["density"] == pytest.approx(want_own["density"]) and "own_matches" not in rows["risk"]
    assert got["own_matches"]["EPE"] == pytest.approx(want_own["EPE"], rel=1e-6)
    assert card["risk"]["held_out"]["mean_error_px"] == pytest.approx(rows["risk"]["confidence"]["mean_error_px"])
    assert rows["risk"]["command"].startswith("stereorisk eval synthetic --seed 2026 --limit 2 --size 64x128 --model ")
    assert rows["risk"]["command"].endswith("--interval 0.9") and card["interval"]["held_out"]["all"]["pixels"] > 0
    assert set(card["risk"]["held_out"]["max_risk"]) == {"0.5", "1", "2", "3"}
    table = capsys.readouterr().out
    assert all(r["label"] in table for r in rows.values()) and "by ground-truth disparity" in table
    assert f"cover {want_own['density']:.1f} % of the scored pixels" in table and "Photo pairs (2 held-out pairs" in table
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


def test_card_real_row_and_photo_training(tmp_path: Path) -> None:
    """The real-data row comes from real_row.py's JSON (two ``eval folder`` reports) as they are, a file
    of another kind is refused, and a photo-pair recipe's card says what it was trained on."""
    mc = _script()
    report = lambda epe, share, **kw: {"metrics": {"all": {"EPE": epe, "bad-1": 20.0, "bad-2": 12.5, "bad-3": 9.0, "pixels": 10}},  # noqa: E731
                                       "phantoms": {"share": share, "pixels": 3}, **kw}
    path = tmp_path / "row.json"
    path.write_text(json.dumps({"model": report(2.25, 0.125), "sgbm": report(1.75, 0.0, sgbm_ranges=[80])}))
    real = mc.real_section(path, Path("stereorisk/models/fast.pt"))
    assert "--model stereorisk/models/fast.pt --json" in real["how"]  # the model the card describes, not the default
    assert real["model"] == {"EPE": 2.25, "bad-1": 20.0, "bad-2": 12.5, "bad-3": 9.0, "phantom_pct": 0.125}
    assert real["sgbm"]["sgbm_ranges"] == [80]
    card = {"eval": {"rows": {}}, "real": real}
    md = mc.markdown({**card, "eval": {"rows": {"r": {"label": "x", "metrics": {r: {"EPE": 1.0, "bad-1": 1.0, "bad-2": 1.0, "bad-3": 1.0}
                                                                                 for r in ("noc", "all")}, "bands": {}}}}})
    assert "| this model | 2.25 | 20.0 % | 12.5 % | 9.0 % | 0.12 % |" in md and "0-80 px" in md
    path.write_text(json.dumps({"model": report(1.0, 0.0)}))
    with pytest.raises(SystemExit, match="real_row.py --json"):
        mc.real_section(path, Path("stereorisk/models/fast.pt"))
    tuned = mc.trained_on({"photo_share": 0.6, "init": "stereorisk/models/default.pt"})
    assert tuned[0].startswith("procedural synthetic") and "fine-tuned" in tuned[0] and "60%" in tuned[0]
    assert "never seen a real stereo pair" in tuned[1]
    mixed = mc.trained_on({"photo_share": 0.6, "amp": "off"})  # the fast network: the mix from its first step
    assert "from the first step" in mixed[0] and "fine-tuned" not in mixed[0] and mixed[0].endswith("fp32")
    assert mixed[1] == tuned[1]
    assert mc.trained_on({"photo_share": 0.0}) == (mc.TRAINED_ON, mc.LIMITS)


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


def test_average_weights_is_the_mean_of_the_states(tmp_path: Path) -> None:
    """The averaged checkpoint's tensors against a mean computed here in float64 from the files; a
    network of another shape is refused."""
    import torch

    from stereorisk import build_model
    from stereorisk.nn.checkpoint import CheckpointError, average_weights, load_checkpoint, model_from_checkpoint, save_checkpoint

    paths = []
    for k in range(3):
        torch.manual_seed(k)
        m = build_model("tiny")
        for buf in m.buffers():  # distinct batch-norm statistics per state
            if buf.is_floating_point():
                buf.uniform_(0.5, 1.5)
        cfg = m.cfg.to_dict()
        if k == 0:  # a state saved before the config had this field (its default) is the same network
            del cfg["range_opening"]
        paths.append(save_checkpoint(tmp_path / f"s{k}.pt", {"model": m.state_dict(), "config": cfg,
                                                             "step": 100 * (k + 1), "recipe": {"name": "t", "preset": "tiny"},
                                                             "optimizer": {"state": {}}}))
    out = average_weights(paths, tmp_path / "avg.pt")
    got = load_checkpoint(out)
    states = [torch.load(p, weights_only=True)["model"] for p in paths]
    for key, value in got["model"].items():
        if value.is_floating_point():
            want = (states[0][key].double() + states[1][key].double() + states[2][key].double()) / 3
            assert torch.allclose(value.double(), want, atol=1e-7), key
        else:
            assert torch.equal(value, states[2][key])
    assert got["step"] == 300 and [s["step"] for s in got["averaged_from"]] == [100, 200, 300]
    assert "optimizer" not in got and model_from_checkpoint(out)[0] is not None
    other = build_model("small")
    bad = save_checkpoint(tmp_path / "other.pt", {"model": other.state_dict(), "config": other.cfg.to_dict(), "step": 1})
    with pytest.raises(CheckpointError, match="another network"):
        average_weights([paths[0], bad], tmp_path / "x.pt")
    with pytest.raises(CheckpointError, match="at least two"):
        average_weights(paths[:1], tmp_path / "y.pt")


def test_the_coarse_stage_alone_is_the_cascades_own_coarse_output(tmp_path: Path) -> None:
    """``training/coarse_stage.py`` scores the cascade's coarse stage by ``coarse_probabilities``:
    the same map as the ``coarse`` output of the network's training-mode forward (batch norms on
    their running statistics, so the two compute alike)."""
    import torch

    from stereorisk.nn.checkpoint import model_from_checkpoint

    model, _ = model_from_checkpoint(fixtures.tiny_checkpoint(tmp_path / "tiny.pt"))
    model.train()
    for m in model.modules():
        if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            m.eval()
    rng = np.random.default_rng(3)
    left = torch.from_numpy(rng.integers(0, 256, (1, 3, 64, 128)).astype(np.float32))
    right = torch.roll(left, -6, dims=3)
    with torch.no_grad():
        want = model(left, right)["coarse"]
        got = _script("coarse_stage").coarse_disparity(model, left, right)
    torch.testing.assert_close(got, want)
