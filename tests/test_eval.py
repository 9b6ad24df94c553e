"""`stereorisk eval` end to end on fixture trees of every benchmark layout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from stereorisk.cli.app import app
from stereorisk.errors import StereoRiskError
from stereorisk.io import write_kitti_disparity
from tests import fixtures


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    return fixtures.tiny_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt")


def _eval(args: list[str]) -> tuple[int, str, object]:
    r = CliRunner().invoke(app, ["eval", *args])
    return r.exit_code, r.output, r.exception


BUILDERS = {
    "kitti15": fixtures.kitti15, "kitti12": fixtures.kitti12, "sceneflow": fixtures.sceneflow,
    "middlebury": fixtures.middlebury, "eth3d": fixtures.eth3d,
}
EXPECTED = {
    "kitti15": ({"noc", "all"}, ["D1-bg", "D1-fg", "D1-all"], 2),
    "kitti12": ({"noc", "all"}, ["Out-2", "Out-3", "Out-4", "Out-5", "Avg"], 2),
    # invalid: the share of non-finite predictions (the Middlebury SDK's column), see metrics.py
    "sceneflow": ({"all"}, ["EPE", "bad-0.5", "bad-1", "bad-2", "bad-3", "invalid"], 1),
    "middlebury": ({"noc", "all"}, ["avgerr", "bad-0.5", "bad-1", "bad-2", "bad-3", "bad-4", "invalid"], 2),
    # ETH3D's two-view program: non-finite predictions lower the coverage instead (metrics.eth3d_image)
    "eth3d": ({"noc", "all"}, ["coverage", "bad-0.5", "bad-1", "bad-2", "bad-4", "avgerr", "rms", "A50", "A90", "A95", "A99"], 2),
}


@pytest.mark.parametrize("name", list(BUILDERS))
def test_every_benchmark_end_to_end(name: str, tmp_path: Path, tiny_ckpt: Path) -> None:
    BUILDERS[name](tmp_path / "data")
    out = tmp_path / "r.json"
    code, output, exc = _eval([name, str(tmp_path / "data"), "--model", str(tiny_ckpt), "--json", str(out)])
    assert code == 0, (output, exc)
    r = json.loads(out.read_text())
    regions, names, pairs = EXPECTED[name]
    assert set(r["metrics"]) == regions and list(r["metrics"]["all"]) == names
    assert r["pairs"] == pairs and r["settings"]["head"] == "risk" and r["seconds_per_pair"] > 0
    assert names[0] in output  # the table uses the benchmark's column names


def test_sceneflow_pass_option_scores_that_pass(tmp_path: Path) -> None:
    """--pass final reads frames_finalpass; both scores the frame of each pass; other datasets refuse it."""
    truth = fixtures.sceneflow(tmp_path / "data")
    preds = tmp_path / "preds"
    preds.mkdir()
    gt = truth["things_test"]["disp"]
    for p in ("cleanpass", "finalpass"):  # a perfect prediction for each pass, named as eval names them
        np.save(preds / f"FlyingThings3D_frames_{p}_TEST_B_0001_left_0007.npy", gt)
    pairs = {}
    for name in ("clean", "final", "both"):
        out = tmp_path / f"{name}.json"
        code, output, exc = _eval(["sceneflow", str(tmp_path / "data"), "--pass", name, "--predictions", str(preds),
                                   "--json", str(out)])
        assert code == 0, (output, exc)
        r = json.loads(out.read_text())
        assert r["settings"]["pass"] == name and r["metrics"]["all"]["EPE"] == pytest.approx(0.0)
        pairs[name] = r["pairs"]
    assert pairs == {"clean": 1, "final": 1, "both": 2}
    (preds / "FlyingThings3D_frames_finalpass_TEST_B_0001_left_0007.npy").unlink()
    r = CliRunner().invoke(app, ["eval", "sceneflow", str(tmp_path / "data"), "--pass", "final", "--predictions", str(preds)])
    assert r.exit_code != 0 and "finalpass" in str(r.exception)  # the final pass's own map is needed, not the clean one
    r = CliRunner().invoke(app, ["eval", "synthetic", "--pass", "final", "--predictions", str(preds)])
    assert r.exit_code != 0 and "SceneFlow's rendering pass" in str(r.exception)


def test_synthetic_both_heads(tmp_path: Path, tiny_ckpt: Path) -> None:
    res = {}
    for head in ("risk", "expectation"):
        out = tmp_path / f"{head}.json"
        code, output, exc = _eval(["synthetic", "--model", str(tiny_ckpt), "--limit", "2", "--size", "64x96",
                                   "--head", head, "--json", str(out)])
        assert code == 0, (output, exc)
        res[head] = json.loads(out.read_text())
        assert res[head]["settings"]["head"] == head
    assert res["risk"]["metrics"]["all"]["EPE"] != res["expectation"]["metrics"]["all"]["EPE"]


def test_adaptive_head_reports_iterations_and_the_huber_head_runs(tmp_path: Path, tiny_ckpt: Path) -> None:
    """--iters adaptive reports mean/max steps per pixel; a tighter --tol needs more; --head huber --beta."""
    from stereorisk.nn.risk import MAX_ADAPTIVE_ITERS

    its = {}
    for tol in (0.3, 0.001):
        out = tmp_path / f"tol{tol}.json"
        code, output, exc = _eval(["synthetic", "--model", str(tiny_ckpt), "--limit", "1", "--size", "64x96",
                                   "--iters", "adaptive", "--tol", str(tol), "--json", str(out)])
        assert code == 0, (output, exc)
        r = json.loads(out.read_text())
        assert r["settings"]["tol"] == tol and "steps per pixel" in output
        its[tol] = r["iterations"]
        assert 1 <= its[tol]["mean"] <= its[tol]["max"] <= MAX_ADAPTIVE_ITERS
        assert its[tol]["pixel_solves"] >= (64 // 4) * (96 // 4)  # at least the coarse stage's pixels
    assert its[0.001]["mean"] > its[0.3]["mean"] + 1
    code, output, exc = _eval(["synthetic", "--model", str(tiny_ckpt), "--limit", "1", "--size", "64x96"])
    assert code == 0 and "steps per pixel" not in output  # fixed steps: nothing to count
    out = tmp_path / "huber.json"
    code, output, exc = _eval(["synthetic", "--model", str(tiny_ckpt), "--limit", "1", "--size", "64x96",
                               "--head", "huber", "--beta", "4", "--json", str(out)])
    assert code == 0, (output, exc)
    r = json.loads(out.read_text())
    assert r["settings"]["head"] == "huber" and r["settings"]["beta"] == 4.0


def test_predictions_folder_is_scored_like_the_devkit(tmp_path: Path) -> None:
    truth = fixtures.kitti15(tmp_path / "data")
    preds = tmp_path / "preds"
    preds.mkdir()
    out_n = out_d = 0
    for name, t in truth.items():
        gt = t["occ"]
        write_kitti_disparity(preds / name, gt + 4.0)  # +4 px: an outlier exactly where 4 > 5 % of gt
        has = gt > 0
        out_n += int((has & (4.0 > 0.05 * gt)).sum())
        out_d += int(has.sum())
    code, output, exc = _eval(["kitti15", str(tmp_path / "data"), "--predictions", str(preds), "--json", str(tmp_path / "r.json")])
    assert code == 0, (output, exc)
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["metrics"]["all"]["D1-all"] == pytest.approx(100 * out_n / out_d, abs=1e-9)
    assert r["density"] == pytest.approx(100.0)


def test_bands_of_saved_predictions_match_a_pixel_loop(tmp_path: Path) -> None:
    """eval's band table (JSON and console) against a plain per-pixel loop over the same files."""
    from stereorisk.data import SyntheticStereo

    ds = SyntheticStereo(2, seed=2026, height=64, width=128, max_disp=192.0)
    preds = tmp_path / "preds"
    preds.mkdir()
    rng = np.random.default_rng(0)
    sums: dict[str, dict[str, list[float]]] = {"all": {}, "noc": {}}
    for i in range(2):
        s = ds[i]
        pred = (s["disp"] + rng.laplace(0, 2.0, s["disp"].shape)).astype(np.float32)
        np.save(preds / f"{s['name']}.npy", pred)
        for gt, p, ok, noc in zip(s["disp"].ravel(), pred.ravel(), s["valid"].ravel(), s["noc"].ravel()):
            if not ok or not gt > 0:
                continue
            band = next(n for n, lo, hi in (("0-32", 0, 32), ("32-64", 32, 64), ("64-128", 64, 128),
                                            ("128-192", 128, 192), ("192+", 192, 1e9)) if lo <= gt < hi)
            for region in ("all", "noc") if noc else ("all",):
                sums[region].setdefault(band, []).append(abs(float(p) - float(gt)))
    out = tmp_path / "r.json"
    code, output, exc = _eval(["synthetic", "--limit", "2", "--size", "64x128", "--predictions", str(preds), "--json", str(out)])
    assert code == 0, (output, exc)
    bands = json.loads(out.read_text())["bands"]
    assert set(bands) == {"all", "noc"}
    for region in ("all", "noc"):
        assert set(bands[region]) == set(sums[region]) and len(sums[region]) >= 3  # the scenes span several bands
        for band, errs in sums[region].items():
            assert bands[region][band]["pixels"] == len(errs)
            assert bands[region][band]["EPE"] == pytest.approx(np.mean(errs), rel=1e-5)
            assert bands[region][band]["bad-3"] == pytest.approx(100 * np.mean(np.array(errs) > 3), rel=1e-6)
    assert sum(len(e) for e in sums["noc"].values()) < sum(len(e) for e in sums["all"].values())  # occlusions exist
    assert "by ground-truth disparity (px; All pixels" in output and "Noc pixels" in output and "64-128" in output


def test_kitti_bands_score_the_hole_filled_prediction(tmp_path: Path) -> None:
    """KITTI bands see the prediction as the devkit scores it: a map valid (50 px) only in its right
    half is filled to 50 px everywhere, so each pixel's error is |50 - gt| (a loop over the GT files)."""
    truth = fixtures.kitti15(tmp_path / "data")
    preds = tmp_path / "preds"
    preds.mkdir()
    errs: dict[str, list[float]] = {}
    for name, t in truth.items():
        pred = np.full_like(t["occ"], np.nan)  # NaN is written as 0, 'no value' in a KITTI PNG
        pred[:, pred.shape[1] // 2:] = 50.0  # the left half is a hole
        write_kitti_disparity(preds / name, pred)
        for gt in t["occ"][t["occ"] > 0]:
            band = "0-32" if gt < 32 else "32-64" if gt < 64 else "64-128"
            errs.setdefault(band, []).append(abs(50.0 - float(gt)))
    code, output, exc = _eval(["kitti15", str(tmp_path / "data"), "--predictions", str(preds), "--json", str(tmp_path / "r.json")])
    assert code == 0, (output, exc)
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["density"] == pytest.approx(50.0, abs=5.0)  # density counts the holes before the fill
    bands = r["bands"]["all"]
    assert set(bands) == set(errs)
    for band, e in errs.items():
        assert bands[band]["pixels"] == len(e)
        assert bands[band]["EPE"] == pytest.approx(np.mean(e), rel=1e-5)
        assert bands[band]["bad-3"] == pytest.approx(100 * np.mean(np.array(e) > 3), rel=1e-6)


def test_bad_invocations(tmp_path: Path, tiny_ckpt: Path) -> None:
    code, _, exc = _eval(["kitti15", str(tmp_path / "missing"), "--model", str(tiny_ckpt)])
    assert code == 1 and isinstance(exc, StereoRiskError) and "does not exist" in str(exc)
    code, _, exc = _eval(["kitti15", str(tmp_path), "--model", str(tiny_ckpt), "--predictions", str(tmp_path)])
    assert isinstance(exc, StereoRiskError) and "not both" in str(exc)
    code, output, _ = _eval(["middle-earth", str(tmp_path), "--model", str(tiny_ckpt)])
    assert code == 2 and "choose one of" in output  # a usage error, like any choice that does not parse
    fixtures.kitti12(tmp_path / "k12")
    preds = tmp_path / "empty"
    preds.mkdir()
    code, _, exc = _eval(["kitti12", str(tmp_path / "k12"), "--predictions", str(preds)])
    assert isinstance(exc, StereoRiskError) and "no prediction for 000000_10" in str(exc)


def test_console_script_error_is_one_line_exit_1(tmp_path: Path) -> None:
    import subprocess
    import sys

    exe = Path(sys.executable).with_name("stereorisk")
    r = subprocess.run([str(exe), "eval", "kitti15", str(tmp_path / "nope"), "--model", str(tmp_path / "m.pt")],
                       capture_output=True, text=True)
    assert r.returncode == 1
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "does not exist" in lines[0] and "Traceback" not in r.stderr


def test_all_nan_prediction_files_score_as_wrong(tmp_path: Path) -> None:
    """Saved .npy maps full of NaN (what a broken model writes) score 100 % bad, not 0 %."""
    import numpy as np

    from stereorisk.data import SyntheticStereo

    ds = SyntheticStereo(2, seed=2026, height=64, width=128, max_disp=192.0)
    preds = tmp_path / "preds"
    preds.mkdir()
    for i in range(2):
        d = ds[i]["disp"].copy()
        if i == 0:
            d[:] = np.nan
        else:
            d[:, ::2] = np.nan  # half NaN, the rest exact
        np.save(preds / f"{ds[i]['name']}.npy", d)
    code, output, exc = _eval(["synthetic", "--predictions", str(preds), "--limit", "2", "--size", "64x128",
                               "--json", str(tmp_path / "r.json")])
    assert code == 0, (output, exc)
    m = json.loads((tmp_path / "r.json").read_text())["metrics"]["all"]
    valid = [ds[i]["valid"] & (ds[i]["disp"] > 0) for i in range(2)]  # the pixels synthetic scoring counts
    n_nan = int(valid[0].sum() + valid[1][:, ::2].sum())
    assert m["bad-3"] == pytest.approx(100.0 * n_nan / (valid[0].sum() + valid[1].sum()))
    assert m["EPE"] == pytest.approx(0.0, abs=1e-6) and m["invalid"] == pytest.approx(m["bad-3"])


def test_eval_scores_pairs_as_they_come_and_matches_scoring_them_all_at_once() -> None:
    import weakref

    from stereorisk.evaluation import metrics
    from stereorisk.evaluation.evaluate import evaluate

    rng = np.random.default_rng(4)
    alive, peak = set(), [0]

    class Pairs:  # 40 synthetic-layout pairs with ground truth; every prediction tracked while alive
        def __len__(self):
            return 40

        def __getitem__(self, i):
            gt = rng.uniform(1, 60, (24, 40)).astype(np.float32)
            valid = rng.random((24, 40)) > 0.2
            return {"name": f"p{i}", "left": np.zeros((24, 40, 3), np.uint8), "right": np.zeros((24, 40, 3), np.uint8),
                    "disp": np.where(valid, gt, 0).astype(np.float32), "valid": valid, "noc": valid & (rng.random((24, 40)) > 0.1)}

    kept = []

    def predict(left, right):
        pred = rng.uniform(0, 64, left.shape[:2]).astype(np.float32)
        key = id(pred)
        alive.add(key)
        weakref.finalize(pred, alive.discard, key)
        peak[0] = max(peak[0], len(alive))
        kept.append(pred.copy())
        return pred

    ds = Pairs()
    result = evaluate("synthetic", ds, predictor=predict)
    assert peak[0] <= 10 < len(ds)  # a few pairs in flight, not all 40
    # the same numbers as scoring every pair in one list (independent: the metric function on all samples)
    rng = np.random.default_rng(4)
    samples = []
    for i in range(40):
        s = ds[i]
        rng.uniform(0, 64, (24, 40))  # keep the generator in step with the run above
        samples.append({"pred": kept[i], "gt": np.where(s["valid"], s["disp"], np.inf), "noc": s["noc"]})
    assert result["metrics"] == metrics.synthetic(samples)["metrics"]


def test_eval_names_the_sceneflow_passes_its_loader_reads() -> None:
    """The request's pass names (checked before OpenCV or PyTorch load) are the loader's."""
    from stereorisk.data.sceneflow import PASS_FOLDERS
    from stereorisk.evaluation.run import PASSES

    assert PASSES == tuple(PASS_FOLDERS)
