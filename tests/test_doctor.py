"""``stereorisk doctor`` on pairs made to fail each check, and infer's --swap / --scale fixes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereorisk.camera.doctor import diagnose

from . import fixtures
from .test_bad_inputs import run_cli


def plane(shift: int, h: int = 200, w: int = 320, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A textured fronto-parallel plane at disparity ``shift`` px: right = left moved left by ``shift``."""
    wide = fixtures.rgb(np.random.default_rng(seed), h, w + shift)
    return np.ascontiguousarray(wide[:, :w]), np.ascontiguousarray(wide[:, shift:])


def status(checks) -> dict[str, str]:
    return {c.name: c.status for c in checks}


def test_a_good_pair_passes_every_check():
    s = status(diagnose(*plane(12)))
    assert s == {"size": "ok", "colour": "ok", "exposure": "ok", "matches": "ok", "rectified": "ok", "order": "ok", "range": "ok"}


@pytest.mark.parametrize("case", ["rows", "swapped", "range", "size", "gray", "exposure"])
def test_each_problem_is_found_with_its_fix(case):
    left, right = plane(12 if case != "range" else 60)
    max_disp = 192.0
    if case == "rows":
        right = np.ascontiguousarray(np.roll(right, 4, axis=0))  # rows 4 px apart: not rectified
    elif case == "swapped":
        left, right = right, left
    elif case == "range":
        max_disp = 32.0
    elif case == "size":
        right = right[:, :-8]
    elif case == "gray":
        left, right = (cv2.cvtColor(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB) for im in (left, right))
    else:
        right = (right * 0.6).astype(np.uint8)
    checks = {c.name: c for c in diagnose(left, right, max_disp=max_disp)}
    name, verdict, words = {"rows": ("rectified", "fail", "rectify first"), "swapped": ("order", "fail", "`swap`"),
                            "range": ("range", "fail", "`scale` 0.5"), "size": ("size", "fail", "one size"),
                            "gray": ("colour", "warn", "gray"), "exposure": ("exposure", "warn", "exposure")}[case]
    assert checks[name].status == verdict and words in checks[name].fix, checks[name]
    others = [c for c in checks.values() if c.name != name and c.status != "ok"]
    assert not others, others


def test_measured_values_are_the_pairs():
    checks = {c.name: c for c in diagnose(*plane(40), max_disp=192.0)}
    assert "median 40)" in checks["range"].value and "0.00 px" in checks["rectified"].value


def test_cli_and_the_fixes_in_infer(tmp_path, monkeypatch, capsys):
    left, right = plane(24, 128, 256)
    fixtures.write_rgb(tmp_path / "l.png", left)
    fixtures.write_rgb(tmp_path / "r.png", right)
    code, out, _ = run_cli(monkeypatch, capsys, "doctor", str(tmp_path / "r.png"), str(tmp_path / "l.png"))
    assert code == 1 and "--swap" in out
    code, out, _ = run_cli(monkeypatch, capsys, "doctor", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--max-disp", "16")
    assert code == 1 and "--scale 0.5" in out
    maps = {}
    for name, args in {"plain": ["l.png", "r.png"], "swap": ["r.png", "l.png", "--swap"],
                       "scale": ["l.png", "r.png", "--scale", "0.5"]}.items():
        files = [str(tmp_path / a) if a.endswith(".png") else a for a in args]
        code, _, err = run_cli(monkeypatch, capsys, "infer", *files, "--model", "sgbm", "--format", "pfm", "--out", str(tmp_path / name))
        assert code == 0, err
        maps[name] = cv2.imread(str(next((tmp_path / name).glob("*_disp.pfm"))), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(maps["plain"], maps["swap"])  # the same pair, the same map
    assert (tmp_path / "swap" / "l_disp.pfm").is_file()  # named after the true left view (issue 54, point 5)
    inner = (slice(16, -16), slice(64, -16))  # away from the borders SGBM cannot match
    assert maps["scale"].shape == left.shape[:2] and abs(np.median(maps["scale"][inner]) - 24) < 0.5


def test_a_tiny_or_textureless_pair_is_not_called_fine(tmp_path, monkeypatch, capsys):
    from .test_bad_inputs import run_cli

    for name, shape in (("tiny", (1, 1, 3)), ("flat", (96, 128, 3))):
        cv2.imwrite(str(tmp_path / f"{name}.png"), np.full(shape, 128, np.uint8))
        cv2.imwrite(str(tmp_path / f"{name}_r.png"), np.full(shape, 130, np.uint8))  # two views, both without texture
        code, out, err = run_cli(monkeypatch, capsys, "doctor", str(tmp_path / f"{name}.png"), str(tmp_path / f"{name}_r.png"))
        assert code == 1 and "Traceback" not in out + err, out + err  # unchecked exits 1, as a failure does
        assert "looks like a rectified" not in out  # nothing checked is not "fine"
        assert ("at least 16x16" if name == "tiny" else "could not check") in out, out


def test_infer_warns_on_its_first_pair_with_the_fix(tmp_path, monkeypatch, capsys):
    left, right = plane(24, 128, 256)
    pairs = {"good": (left, right), "swapped": (right, left), "rows": (left, np.roll(right, 4, axis=0)),
             "same": (left, left), "far": plane(60, 128, 256)}
    for name, (a, b) in pairs.items():
        fixtures.write_rgb(tmp_path / name / "l.png", a)
        fixtures.write_rgb(tmp_path / name / "r.png", b)
    for k, (name, extra, words) in enumerate((("good", [], None), ("swapped", [], "--swap"), ("swapped", ["--swap"], None),
                                              ("rows", [], "--rectify"), ("same", [], "identical views"),
                                              ("swapped", ["--no-check"], None), ("far", ["--sgbm-range", "32"], "--scale 0.5"),
                                              ("far", ["--sgbm-range", "32", "--scale", "0.5"], None))):
        files = [str(tmp_path / name / f) for f in ("l.png", "r.png")]
        code, text, err = run_cli(monkeypatch, capsys, "infer", *files, "--model", "sgbm", "--format", "pfm", *extra,
                                  "--out", str(tmp_path / "out" / str(k)))
        warnings = [ln for ln in err.splitlines() if ln.startswith("warning")]
        assert code == 0, (name, text + err)  # the run goes on: a warning, not a refusal
        if words is None:
            assert not warnings, (name, extra, warnings)
        else:
            assert len(warnings) == 1 and words in warnings[0] and "--no-check" in warnings[0], (name, extra, warnings)
    code, text, _ = run_cli(monkeypatch, capsys, "doctor", str(tmp_path / "same/l.png"), str(tmp_path / "same/r.png"))
    assert code == 1 and "identical views" in text


def test_a_swapped_pair_with_too_few_matches_to_tell_exits_1(tmp_path, monkeypatch, capsys):
    """Issue 53, class 11: a few textured spots on a flat scene, the views swapped. Too few matches
    to check the order is "could not check" and exit 1 (it was exit 0, the swap unseen)."""
    from stereorisk.matching import MIN_MATCHES, matches

    from .test_bad_inputs import run_cli

    rng = np.random.default_rng(3)
    left = np.full((128, 256, 3), 128, np.uint8)
    for y, x in ((30, 40), (90, 200)):  # two small spots: a handful of ORB features
        left[y:y + 10, x:x + 10] = rng.integers(0, 256, (10, 10, 3), dtype=np.uint8)
    right = np.roll(left, 6, axis=1)  # the right camera's view, given as LEFT: negative disparities
    assert len(matches(right, left)) < MIN_MATCHES
    fixtures.write_rgb(tmp_path / "l.png", right)
    fixtures.write_rgb(tmp_path / "r.png", left)
    code, out, err = run_cli(monkeypatch, capsys, "doctor", str(tmp_path / "l.png"), str(tmp_path / "r.png"))
    flat = " ".join(out.split())
    assert code == 1 and "could not check" in flat and "looks like a rectified" not in flat, out + err
