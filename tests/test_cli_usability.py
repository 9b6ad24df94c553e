"""What a new user trips over (issue 15, point 4), each through the real command line."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from stereorisk.cli.app import app
from stereorisk.cli.evaluate import json_safe
from tests import fixtures
from tests.tolerances import assert_gate

ROOT = Path(__file__).resolve().parents[1]
EXE = Path(sys.executable).with_name("stereorisk")


def cli(*args: str, cwd: Path | None = None, columns: str | None = None) -> subprocess.CompletedProcess:
    """The console script with stdout piped (not a terminal), as in a log or CI."""
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    if columns:
        env["COLUMNS"] = columns
    return subprocess.run([str(EXE), *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=600)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return fixtures.tiny_checkpoint(tmp_path_factory.mktemp("m") / "tiny.pt")


def test_export_out_with_suffix_is_taken_as_given_and_piped_tables_keep_their_numbers(tmp_path: Path, tiny: Path) -> None:
    r = cli("export", "--onnx", "--torchscript", "--dynamic", "--checkpoint", str(tiny), "--height", "64",
            "--width", "128", "--out", str(tmp_path / "m.onnx"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "m.onnx").is_file() and (tmp_path / "m.ts").is_file()
    assert not list(tmp_path.glob("*.onnx.*"))  # no m.onnx.onnx / m.onnx.ts
    # piped: the 10-column table is not cut at 80 columns (no ellipsis, 4-decimal numbers intact)
    assert "…" not in r.stdout and re.search(r"\d\.\d{4} ", r.stdout), r.stdout
    assert max(len(line) for line in r.stdout.splitlines()) > 80


def test_a_checkpoint_and_its_onnx_export_agree_by_default(tmp_path: Path, tiny: Path) -> None:
    from stereorisk.runtime.predict import Predictor

    r = cli("export", "--onnx", "--dynamic", "--checkpoint", str(tiny), "--height", "64", "--width", "128",
            "--out", str(tmp_path / "t"))
    assert r.returncode == 0, r.stderr
    rng = np.random.default_rng(3)
    left, right = (rng.integers(0, 256, (70, 100, 3), dtype=np.uint8) for _ in range(2))
    pt, onnx_ = Predictor.from_path(tiny), Predictor.from_path(tmp_path / "t.onnx")
    assert pt.info["iters"] == onnx_.info["iters"] == 11
    assert_gate(pt(left, right), onnx_(left, right), "onnx vs checkpoint (default iterations)")
    assert Predictor.from_path(tiny, iters="adaptive").info["iters"] is None  # the paper's Algorithm 1, on request
    assert Predictor.from_path(tiny, iters=5).info["iters"] == 5


def test_help_shows_defaults_whole_sentences_and_real_examples() -> None:
    r = cli("infer", "--help", columns="200")
    assert r.returncode == 0
    assert "(default: the shipped model)" in r.stdout and "(default: the runtime's)" in r.stdout
    # a docstring paragraph is one line at a wide terminal, not the source's line breaks
    assert re.search(r"NAME_disp\.png \(KITTI 16-bit, disparity \* 256\), NAME_disp\.pfm, NAME_disp\.npy", r.stdout)
    for example in re.findall(r"stereorisk infer (samples/\S+) (samples/\S+)", r.stdout):
        assert all((ROOT / p).is_file() for p in example), example
    assert "[default: auto]" in cli("eval", "--help", columns="200").stdout.split("--device", 1)[1].split("\n")[0]


@pytest.mark.parametrize("args", [
    ["eval", "nosuchset"],
    ["eval", "synthetic", "--device", "gpu"],
    ["eval", "synthetic", "--head", "median"],
    ["infer", "a.png", "b.png", "--device", "gpu"],
    ["infer", "a.png", "b.png", "--iters", "many"],
    ["infer", "a.png", "b.png", "--format", "jpeg"],
    ["submit", "kitti16", "."],
    ["export", "--onnx", "--checkpoint", "x.pt", "--exporter", "magic"],
    ["train", "--recipe", "nosuchrecipe"],
])
def test_usage_errors_exit_2_everywhere(args: list[str], tmp_path: Path) -> None:
    r = cli(*args, cwd=tmp_path)
    assert r.returncode == 2, (args, r.returncode, r.stderr)
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize(("args", "new"), [
    (["infer", "a.png", "b.png", "--model", "sgbm", "--max-disp", "64"], "--sgbm-range"),
    (["eval", "synthetic", "--max-disp", "64"], "--gt-max"),
    (["synthetic", "--out", "s", "--max-disp", "64"], "--scene-max-disp"),
])
def test_max_disp_has_one_meaning_and_its_old_uses_name_the_new_flag(args: list[str], new: str, tmp_path: Path) -> None:
    """Issue 54, point 3: --max-disp is the model's range (doctor); SGBM's search range, the ground
    truth scored and the generator's bound have names of their own, and the old spelling says which."""
    r = cli(*args, cwd=tmp_path)
    lines = [ln for ln in r.stderr.splitlines() if "--max-disp" in ln]
    assert r.returncode == 2 and lines and f"is now {new}" in " ".join(r.stderr.split()), r.stderr
    assert not any(tmp_path.iterdir())  # refused before anything ran
    for command in ("infer", "eval", "synthetic", "doctor"):
        shown = cli(command, "--help", columns="200").stdout
        assert ("--max-disp" in shown) == (command == "doctor"), command


def test_eval_scores_what_infer_wrote(tmp_path: Path, tiny: Path) -> None:
    fixtures.kitti15(tmp_path / "k")
    r = cli("infer", str(tmp_path / "k/training/image_2"), str(tmp_path / "k/training/image_3"), "--model", str(tiny),
            "--out", str(tmp_path / "pred"), "--format", "png16")
    assert r.returncode == 0, r.stderr
    scores = {}
    for how in (["--predictions", str(tmp_path / "pred")], ["--model", str(tiny)]):
        out = tmp_path / f"{how[0][2:]}.json"
        r = cli("eval", "kitti15", str(tmp_path / "k"), *how, "--json", str(out))
        assert r.returncode == 0, r.stderr
        scores[how[0]] = json.loads(out.read_text())["metrics"]["all"]["D1-all"]
    assert abs(scores["--predictions"] - scores["--model"]) < 1e-6  # 1/256-px PNG rounding moves no outlier here


def test_eval_json_is_strict_json(tmp_path: Path, tiny: Path) -> None:
    assert json_safe({"a": float("nan"), "b": [1.0, float("inf")], "c": np.float32(2.5)}) == {"a": None, "b": [1.0, None], "c": 2.5}
    fixtures.kitti15(tmp_path / "k")
    for f in (tmp_path / "k/training/obj_map").glob("*.png"):  # no foreground: D1-fg is 0/0
        cv2.imwrite(str(f), np.zeros_like(cv2.imread(str(f), cv2.IMREAD_UNCHANGED)))
    out = tmp_path / "r.json"
    r = cli("eval", "kitti15", str(tmp_path / "k"), "--model", str(tiny), "--json", str(out))
    assert r.returncode == 0, r.stderr

    def refuse(token: str):
        raise AssertionError(f"non-standard JSON token {token}")

    data = json.loads(out.read_text(), parse_constant=refuse)
    assert data["metrics"]["all"]["D1-fg"] is None


@pytest.mark.skipif(not (ROOT / "stereorisk/models/default.pt").is_file(), reason="no shipped checkpoint")
def test_head_change_on_the_shipped_model_says_where_its_checkpoint_is(tmp_path: Path) -> None:
    r = cli("eval", "synthetic", "--head", "expectation", "--limit", "1", "--size", "64x128", cwd=tmp_path)
    assert r.returncode == 1 and "default.pt" in r.stderr and "--model" in r.stderr, r.stderr


def test_resuming_a_finished_run_says_so(tmp_path: Path) -> None:
    args = ["train", "--recipe", "synthetic", "--preset", "tiny", "--steps", "2", "--crop", "64x128", "--batch-size", "1",
            "--workers", "0", "--set", "val_samples=1", "--set", "synthetic_max_disp=32", "--out", str(tmp_path / "run")]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "complete" in r.output and "stereorisk export" in r.output
    again = CliRunner().invoke(app, ["train", "--resume", str(tmp_path / "run/last.pt")])
    assert again.exit_code == 0, again.output
    assert "nothing to train" in again.output and "loss nan" not in again.output and "--resume" not in again.output


def test_set_parses_optional_recipe_fields_with_their_declared_types(tmp_path: Path) -> None:
    from stereorisk.nn.checkpoint import load_checkpoint

    args = ["train", "--recipe", "synthetic", "--preset", "tiny", "--steps", "1", "--crop", "64x128", "--batch-size", "1",
            "--workers", "0", "--set", "val_samples=1", "--set", "synthetic_max_disp=32", "--set", "max_disp=32",
            "--set", "coarse_hypotheses=8", "--set", "init=none", "--out", str(tmp_path / "run")]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    cfg = load_checkpoint(tmp_path / "run/last.pt")["config"]
    assert cfg["max_disp"] == 32.0 and isinstance(cfg["max_disp"], float) and cfg["coarse_hypotheses"] == 8
    bad = CliRunner().invoke(app, args[:-2] + ["--set", "coarse_hypotheses=many", "--out", str(tmp_path / "r2")])
    assert bad.exit_code == 1 and "expected an int" in str(bad.exception)


def test_flags_show_no_value_placeholder_in_help() -> None:
    from typer.testing import CliRunner

    from stereorisk.cli.app import app

    for cmd in ("infer", "eval", "export", "submit", "train", "synthetic", "doctor", "validate", ""):
        r = CliRunner().invoke(app, [cmd, "--help"] if cmd else ["--help"], env={"COLUMNS": "200"}, terminal_width=200)
        assert r.exit_code == 0 and "--" in r.output, r.output
        assert "--help" in r.output and not [line for line in r.output.splitlines()
                                             if "<bool>" in line or "BOOLEAN" in line], (cmd, r.output)


def test_the_folder_layout_is_documented_where_the_command_is() -> None:
    """Issue 54, point 5: eval's --help and docs/evaluation.md give the folder layout (files, ground
    truth formats, noc/), as stereorisk.data.folder reads it."""
    shown = " ".join(cli("eval", "--help", columns="200").stdout.split())
    for words in ("ROOT/left/NAME.png", "ROOT/right/NAME.png", "ROOT/disp/NAME.pfm|png|npy", "ROOT/noc/NAME.png"):
        assert words in shown, words
    page = (ROOT / "docs/evaluation.md").read_text()
    assert "## Your own data: `eval folder`" in page and "ROOT/noc/NAME.png" in page
    for sub in ("left", "right", "disp", "noc"):  # the folders the loader reads are the ones documented
        assert f'"{sub}"' in (ROOT / "stereorisk/data/folder.py").read_text() and f"ROOT/{sub}/" in page
