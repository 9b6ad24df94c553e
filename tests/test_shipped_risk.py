"""The shipped model's calibrated risk map (issue 51, point 5), as ``infer`` runs it (the ONNX export
through the torch-free Predictor), on the README's sample pair and on held-out scenes: no calibrated
value holds more than 2 % of the pixels, what ``--max-risk T`` keeps grows with T, and the lower-risk
half is at least twice as accurate as the whole map.

Two of the issue's targets the calibrated risk does not reach, kept as strict xfails (each fails
once it starts to pass, so the mark is removed with the fix). On the sample pair the EPE of what
``--max-risk 1, 2, 3`` keeps does not rise with T: 0.26, 0.25 and 0.29 px (the third campaign's
model), where ``--max-risk 1`` keeps 0.09 % of the pixels, a patch of ~120 px (the export's
``risk_edge`` 16 moved the pair's former lowest-risk pixels, wrong by ~3 px where the refined window
ended below the truth, to the top of the map; the lower-risk half's EPE is 0.09x the map's). And per
decile of risk on held-out scenes the calibrated risk is not within 15 % of the mean error: on this
draw (6 + 6 scenes) the pooled ratios are 0.69-2.15, deciles 2-8 conservative (photo pairs and
synthetic scenes relate risk to error differently; one table serves both). That is also a matter of
sample size: a decile's mean error is dominated by a few per cent of confidently wrong pixels,
clustered by scene, so on 6 + 6 scenes a scene bootstrap puts each decile's ratio anywhere in about
0.6-3x (``python training/risk_deciles.py 4051 6``, its last two rows), and on 24 + 24 in about +-35 %."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stereorisk.io import read_image, read_pfm
from stereorisk.runtime.predict import DEFAULT_MODEL, Predictor

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not Path(DEFAULT_MODEL).is_file(), reason="no shipped model in this tree")

# Held-out scenes for the per-decile check: seeds of their own (not training 2024 / 3034 / 5051, the
# card's 2026, the selections' 2027 / 2028 or the calibration's 7000001), both kinds of the held-out mix.
SEED, SCENES = 4051, 6


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    return Predictor.from_path(DEFAULT_MODEL, risk=True)


def _errors(predictor: Predictor, left, right, gt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    disp, risk = predictor.predict(left, right)
    valid = np.isfinite(gt) & (gt > 0)
    return np.abs(disp - gt)[valid].astype(np.float64), risk[valid].astype(np.float64), risk


def _assert_ranks(err: np.ndarray, risk: np.ndarray, whole: np.ndarray, what: str) -> None:
    top = np.unique(whole, return_counts=True)[1].max() / whole.size
    assert top <= 0.02, f"{what}: one calibrated value holds {100 * top:.1f} % of the pixels"
    shares = [float((risk <= t).mean()) for t in (1.0, 2.0, 3.0)]
    assert 0 < shares[0] < shares[1] < shares[2], (what, shares)
    half = risk <= np.median(risk)
    assert err[half].mean() <= 0.5 * err.mean(), (what, err[half].mean(), err.mean())


def _kept_epe(err: np.ndarray, risk: np.ndarray) -> list[float]:
    """The EPE of what ``--max-risk 1, 2, 3`` keeps."""
    return [float(err[risk <= t].mean()) for t in (1.0, 2.0, 3.0)]


def _sample(predictor: Predictor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    left, right = (read_image(ROOT / f"samples/synthetic/{side}/0007_000000.png") for side in ("left", "right"))
    return _errors(predictor, left, right, read_pfm(ROOT / "samples/synthetic/disp/0007_000000.pfm"))


def _held_out(predictor: Predictor) -> tuple[np.ndarray, np.ndarray]:
    from stereorisk.evaluation.evaluate import open_dataset

    errs, risks = [], []
    for name in ("synthetic", "photopairs"):
        for s in open_dataset(name, None, limit=SCENES, seed=SEED, size=(256, 512)):
            err, risk, whole = _errors(predictor, s["left"], s["right"], np.where(s["valid"] > 0, s["disp"], np.nan))
            top = np.unique(whole, return_counts=True)[1].max() / whole.size
            assert top <= 0.02, f"{name} scene: one calibrated value holds {100 * top:.1f} % of the pixels"
            errs.append(err), risks.append(risk)
    return np.concatenate(errs), np.concatenate(risks)


@pytest.fixture(scope="module")
def held_out(predictor: Predictor) -> tuple[np.ndarray, np.ndarray]:
    return _held_out(predictor)


def test_the_risk_map_ranks_the_readme_sample_pair(predictor: Predictor) -> None:
    _assert_ranks(*_sample(predictor), "sample pair")


def test_the_risk_map_ranks_held_out_scenes_and_its_mean_is_the_error(held_out) -> None:
    err, risk = held_out
    _assert_ranks(err, risk, risk, "held-out scenes")
    assert risk.mean() == pytest.approx(err.mean(), rel=0.15)
    kept = _kept_epe(err, risk)
    assert kept[0] < kept[1] < kept[2] < err.mean(), kept


@pytest.mark.xfail(strict=True, reason="issue 51: --max-risk 1 keeps 0.09 % of the sample pair at 0.26 px, 2 keeps 48 % at 0.25 px")
def test_what_max_risk_keeps_on_the_sample_pair_grows_in_epe(predictor: Predictor) -> None:
    err, risk, _ = _sample(predictor)
    kept = _kept_epe(err, risk)
    assert kept[0] < kept[1] < kept[2] < err.mean(), kept


@pytest.mark.xfail(strict=True, reason="issue 51: deciles 2-8 are 28-115 % conservative on 6 + 6 scenes (one table for photo pairs and scenes)")
def test_the_calibrated_risk_is_the_mean_error_per_decile_on_held_out_scenes(held_out) -> None:
    err, risk = held_out
    for i, part in enumerate(np.array_split(np.argsort(risk, kind="stable"), 10)):
        assert risk[part].mean() == pytest.approx(err[part].mean(), rel=0.15), f"decile {i + 1}"
