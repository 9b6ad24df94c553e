"""The ``folder`` dataset (a user's ROOT/left, right, disp): layouts, sparse ground truth, eval and a
``custom`` fine-tune, checked against the files as written."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from stereorisk.data import DatasetLayoutError, FolderStereo

from . import fixtures
from .test_bad_inputs import run_cli


@pytest.fixture(scope="module")
def synthetic_tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("folder") / "syn"
    from stereorisk.cli.app import app
    from typer.testing import CliRunner

    r = CliRunner().invoke(app, ["synthetic", "--out", str(root), "--count", "3", "--size", "64x128", "--scene-max-disp", "32"])
    assert r.exit_code == 0, r.output
    return root


def test_stereorisk_synthetic_output_is_a_folder_dataset(synthetic_tree):
    ds = FolderStereo(synthetic_tree)
    assert len(ds) == 3
    s = ds[0]
    gt = cv2.imread(str(synthetic_tree / "disp" / f"{s['name']}.pfm"), cv2.IMREAD_UNCHANGED)  # the .pfm wins over the .png
    noc = cv2.imread(str(synthetic_tree / "noc" / f"{s['name']}.png"), cv2.IMREAD_GRAYSCALE)
    assert np.array_equal(s["disp"][s["valid"]], gt[s["valid"]]) and s["valid"].mean() > 0.99
    assert np.array_equal(s["noc"], (noc > 0) & s["valid"])
    assert np.array_equal(s["left"], cv2.cvtColor(cv2.imread(str(synthetic_tree / "left" / f"{s['name']}.png")), cv2.COLOR_BGR2RGB))


def test_sparse_ground_truth_in_every_format_and_sub_folders(tmp_path):
    rng = np.random.default_rng(0)
    h, w = 32, 48
    truth = {}
    for key, fmt in (("seqA/0001", "png"), ("seqA/0002", "npy"), ("seqB/0001", "pfm")):
        img = fixtures.rgb(rng, h, w)
        fixtures.write_rgb(tmp_path / "left" / f"{key}.png", img)
        fixtures.write_rgb(tmp_path / "right" / f"{key}.jpg" if fmt == "npy" else tmp_path / "right" / f"{key}.png", img)
        disp = rng.uniform(1, 30, (h, w)).astype(np.float32)
        holes = rng.random((h, w)) < 0.7  # LiDAR-like: most pixels without ground truth
        path = tmp_path / "disp" / f"{key}.{fmt}"
        path.parent.mkdir(parents=True, exist_ok=True)
        if fmt == "png":
            raw = fixtures.write_u16(path, np.where(holes, 0, disp))  # the 16-bit values written
            disp, valid = raw / 256.0, raw > 0
        else:
            raw = np.where(holes, np.where(rng.random((h, w)) < 0.5, np.nan, np.inf), disp).astype(np.float32)
            raw[0, 0] = 0.0  # 0 is "no ground truth" too
            np.save(path, raw) if fmt == "npy" else fixtures.write_pfm(path, raw)
            valid = np.isfinite(raw) & (raw > 0)
        truth[key] = (np.where(valid, disp, 0), valid)
    ds = FolderStereo(tmp_path)
    assert [ds[i]["name"] for i in range(len(ds))] == ["seqA/0001", "seqA/0002", "seqB/0001"]
    for i in range(len(ds)):
        s = ds[i]
        disp, valid = truth[s["name"]]
        assert np.array_equal(s["valid"], valid) and np.allclose(s["disp"][valid], disp[valid]), s["name"]
        assert np.array_equal(s["noc"], valid)  # no noc/ folder: all ground truth counts as visible


def test_incomplete_or_bad_trees_are_one_line_errors(tmp_path, synthetic_tree):
    import shutil

    root = tmp_path / "t"
    shutil.copytree(synthetic_tree, root)
    name = sorted((root / "right").glob("*.png"))[1]
    name.unlink()
    with pytest.raises(DatasetLayoutError, match=f"left/{name.name} has no right/{name.stem}"):
        FolderStereo(root)
    shutil.rmtree(root / "disp")
    with pytest.raises(DatasetLayoutError, match="no disp/ folder"):
        FolderStereo(root)
    bad = tmp_path / "b"
    shutil.copytree(synthetic_tree, bad)
    for p in (bad / "disp").glob("*"):
        p.unlink()
    first = sorted((bad / "left").glob("*.png"))[0].stem
    np.save(bad / "disp" / f"{first}.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    for p in sorted((bad / "left").glob("*.png"))[1:]:
        np.save(bad / "disp" / f"{p.stem}.npy", np.zeros((64, 128), np.float32))
    with pytest.raises(ValueError, match="its array is object"):  # refused from the header, never unpickled
        FolderStereo(bad)[0]


def test_eval_folder_by_hand_and_a_custom_fine_tune(synthetic_tree, tmp_path, monkeypatch, capsys):
    # predictions = ground truth + 2 px: EPE 2, bad-1 100 % (errors > 1 px), bad-3 0 %
    preds = tmp_path / "preds"
    preds.mkdir()
    for p in (synthetic_tree / "disp").glob("*.pfm"):
        gt = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        np.save(preds / f"{p.stem}.npy", (gt + 2.0).astype(np.float32))
    code, out, err = run_cli(monkeypatch, capsys, "eval", "folder", str(synthetic_tree), "--predictions", str(preds),
                             "--json", str(tmp_path / "r.json"))
    assert code == 0, err
    m = json.loads((tmp_path / "r.json").read_text())["metrics"]["all"]
    assert m["EPE"] == pytest.approx(2.0, abs=1e-4) and m["bad-1"] == pytest.approx(100.0) and m["bad-3"] == 0.0
    ckpt = fixtures.tiny_checkpoint(tmp_path / "tiny.pt")
    code, out, err = run_cli(monkeypatch, capsys, "train", "--recipe", "custom", "--data", str(synthetic_tree), "--init", str(ckpt),
                             "--preset", "tiny", "--steps", "2", "--crop", "64x128", "--batch-size", "1", "--workers", "0",
                             "--set", "val_samples=1", "--set", "val_every=2", "--out", str(tmp_path / "run"))
    assert code == 0, err
    from stereorisk.nn.checkpoint import load_checkpoint

    state = load_checkpoint(tmp_path / "run" / "last.pt")
    assert state["step"] == 2 and state["recipe"]["dataset"] == "folder" and state["recipe"]["name"] == "custom"


def test_eval_never_writes_into_what_it_reads(synthetic_tree, monkeypatch, capsys):
    gt = sorted((synthetic_tree / "disp").glob("*.png"))[0]
    before = gt.read_bytes()
    for extra in (["--json", str(gt), "--force"], ["--json", str(synthetic_tree / "new.json")],
                  ["--plots", str(synthetic_tree / "disp")]):
        code, _, err = run_cli(monkeypatch, capsys, "eval", "folder", str(synthetic_tree), "--model", "sgbm", *extra)
        assert code == 1 and "lies in what this run reads" in err, err
    assert gt.read_bytes() == before and not (synthetic_tree / "new.json").exists()


def test_ambiguous_images_and_trees_without_ground_truth_are_refused(synthetic_tree, tmp_path, monkeypatch, capsys):
    import shutil

    tree = tmp_path / "t"
    shutil.copytree(synthetic_tree, tree)
    first = sorted((tree / "left").glob("*.png"))[0]
    cv2.imwrite(str(first.with_suffix(".jpg")), cv2.imread(str(sorted((tree / "left").glob("*.png"))[1])))
    code, _, err = run_cli(monkeypatch, capsys, "eval", "folder", str(tree), "--model", "sgbm")
    assert code == 1 and "have one name" in err and first.name in err, err
    first.with_suffix(".jpg").unlink()
    for p in (tree / "disp").glob("*.pfm"):
        p.unlink()
    for p in (tree / "disp").glob("*.png"):  # KITTI encoding: 0 = no ground truth
        cv2.imwrite(str(p), np.zeros(cv2.imread(str(p), cv2.IMREAD_UNCHANGED).shape, np.uint16))
    code, out, err = run_cli(monkeypatch, capsys, "eval", "folder", str(tree), "--model", "sgbm")
    assert code == 1 and "has a ground-truth pixel" in err, out + err
