"""Packaging and the command line: the wheel's layout, --version and --help."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

from typer.testing import CliRunner

import stereorisk
from stereorisk.cli.app import app

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_installs_subpackages_under_stereorisk(tmp_path: Path) -> None:
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), str(ROOT)],
        check=True,
    )
    (wheel,) = tmp_path.glob("stereorisk-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"stereorisk"}, tops  # no generic top-level `export` or `cli`
    assert "stereorisk/export/__init__.py" in names and "stereorisk/cli/app.py" in names
    # every module of the source tree is in the wheel (a sub-package missing from the setuptools
    # list would only show up after a non-editable install), and so is the shipped model
    for src, dest in (("stereorisk", "stereorisk"), ("export", "stereorisk/export"), ("cli", "stereorisk/cli")):
        for f in (ROOT / src).rglob("*"):
            if f.suffix in (".py", ".onnx", ".json") or (f.suffix == ".pt" and f.parent.name == "models"):
                rel = f"{dest}/{f.relative_to(ROOT / src).as_posix()}"
                assert rel in names, f"{rel} is missing from the wheel"
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "stereorisk = stereorisk.cli.app:main" in zipfile.ZipFile(wheel).read(entry).decode()


def test_console_script_version() -> None:
    exe = Path(sys.executable).with_name("stereorisk")
    out = subprocess.run([str(exe), "--version"], capture_output=True, text=True, check=True).stdout
    assert out.strip() == f"stereorisk {stereorisk.__version__}"


def test_no_arguments_shows_help() -> None:
    result = CliRunner().invoke(app, [])
    assert "Usage" in result.output and "models" in result.output


def test_models_lists_presets_with_parameter_counts(tmp_path: Path, monkeypatch) -> None:
    from stereorisk.nn.networks import build_model
    from stereorisk.runtime.predict import DEFAULT_MODEL

    result = CliRunner().invoke(app, ["models"])
    assert result.exit_code == 0
    assert "9,219,984" in result.output and "small" in result.output
    fast = sum(p.numel() for p in build_model("fast").parameters())
    def rows(text: str) -> dict[str, str]:
        return {ln.split("│")[1].strip(): ln for ln in text.splitlines() if ln.count("│") > 3}

    shipped, presets = result.output.split("Model presets")
    assert f"{fast:,}" in rows(presets)["fast"].split("│")[2]  # the 2-D preset (config.ARCH_PRESETS) too
    assert ("yes" in rows(shipped)["default"]) == DEFAULT_MODEL.is_file() and str(DEFAULT_MODEL) in rows(shipped)["default"]
    # the shipped models as --model NAME opens them: a fast.onnx beside default.onnx is listed as installed
    monkeypatch.setattr("stereorisk.runtime.predict.MODELS_DIR", tmp_path)
    (tmp_path / "fast.onnx").write_bytes(b"x")
    shown = rows(CliRunner().invoke(app, ["models"]).output.split("Model presets")[0])
    assert "yes" in shown["fast"] and "no (" in shown["default"]
