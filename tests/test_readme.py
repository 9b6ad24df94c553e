"""Every command in the ```bash blocks of the README and then of the docs pages it links (DOC_PAGES,
in that order: later pages use what earlier ones made) runs as written, in a scratch folder that
holds the repository's samples/ and a KITTI 2015 tree at datasets/KITTI2015. `pip install` steps are
what CI itself runs, and `python -m pytest` is this suite, so those two are not re-run here. The
library page's torch-free example runs with torch made unimportable."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereorisk.runtime.predict import DEFAULT_MODEL, Predictor

from . import fixtures

ROOT = Path(__file__).resolve().parents[1]


# The pages whose commands run after the README's, in this order.
DOC_PAGES = ("install", "infer", "training", "evaluation", "export", "model-card", "network", "library")
MAX_README_LINES = 250  # a landing page: the detail lives in docs/


def readme_commands(pages: tuple[str, ...] = ("README.md", *(f"docs/{p}.md" for p in DOC_PAGES))) -> list[str]:
    commands = []
    text = "\n".join((ROOT / page).read_text() for page in pages)
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            parts = [p.strip() for p in line.split("&&")]
            parts = [p for p in parts if p and not p.startswith("pip ") and p != "python -m pytest"]
            commands += parts
    return commands


def test_readme_is_a_landing_page_whose_links_resolve() -> None:
    text = (ROOT / "README.md").read_text()
    assert text.count("\n") <= MAX_README_LINES
    for page in ("README.md", *(f"docs/{p}.md" for p in (*DOC_PAGES, "layout", "safety"))):
        body = (ROOT / page).read_text()
        for target in re.findall(r"\]\(([^)#\s]+)", body):  # every relative link names a file that exists
            if "://" not in target:
                assert ((ROOT / page).parent / target).exists(), (page, target)


def test_library_example_runs_without_torch(tmp_path: Path) -> None:
    code = re.findall(r"```python\n(.*?)```", (ROOT / "docs/library.md").read_text(), flags=re.S)[0]
    shutil.copytree(ROOT / "samples", tmp_path / "samples")
    r = subprocess.run([sys.executable, "-c", "import sys; sys.modules['torch'] = None\n" + code], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "of pixels kept" in r.stdout, r.stderr


def test_readme_has_the_commands_the_brief_asks_for() -> None:
    cmds = readme_commands(("README.md",))
    for verb in ("infer", "submit", "eval", "export", "train"):
        assert any(c.startswith(f"stereorisk {verb}") for c in cmds), verb
    text = (ROOT / "README.md").read_text()
    assert 'pip install ".[cpu]" && stereorisk infer samples/' in text and 'pip install -e ".[test]" && python -m pytest' in text


@pytest.mark.skipif(not (ROOT / "stereorisk/models/default.onnx").is_file(), reason="no shipped model in this tree")
def test_every_readme_command_runs(tmp_path: Path) -> None:
    shutil.copytree(ROOT / "samples", tmp_path / "samples")
    fixtures.kitti15(tmp_path / "datasets/KITTI2015", sizes=((64, 100), (70, 96)))
    exe_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": exe_dir + os.pathsep + os.environ.get("PATH", "")}
    # Issue 54, point 1: the README's commands run in the install the README gives for each: all but
    # training and export after its `pip install ".[cpu]"` (no PyTorch, no scikit-image)
    text = (ROOT / "README.md").read_text()
    assert 'pip install ".[cpu]" && stereorisk infer' in text and '".[cpu,train]"' in text
    venv = cpu_only_venv()
    probe = subprocess.run([str(venv / "bin/python"), "-c", "import importlib.util as u; print(u.find_spec('torch'), u.find_spec('skimage'))"],
                           capture_output=True, text=True, timeout=120)
    assert probe.stdout.split() == ["None", "None"], probe.stdout + probe.stderr
    cpu_env = {k: v for k, v in env.items() if k != "VIRTUAL_ENV"}
    cpu_env["PATH"] = str(venv / "bin") + os.pathsep + os.environ.get("PATH", "")
    in_readme = len(readme_commands(("README.md",)))
    commands = readme_commands()
    assert any(c.startswith("stereorisk eval synthetic") for c in commands[:in_readme])
    for i, cmd in enumerate(commands):
        cpu_only = i < in_readme and not cmd.startswith(TORCH_COMMANDS)
        r = subprocess.run(cmd, shell=True, cwd=tmp_path, env=cpu_env if cpu_only else env, capture_output=True, text=True,
                           timeout=600)
        where = "the .[cpu] install" if cpu_only else "the test install"
        assert r.returncode == 0, f"README command failed in {where}: {cmd}\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
        assert "Traceback" not in r.stderr, cmd
    # the demo wrote a 16-bit disparity map of the sample's size, within the shipped model's range,
    # and its colour image (how close it is to the ground truth is the model's quality: model card)
    raw = cv2.imread(str(tmp_path / "demo/0007_000000_disp.png"), cv2.IMREAD_UNCHANGED)
    gt = cv2.imread(str(tmp_path / "samples/synthetic/disp/0007_000000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == gt.shape
    top = Predictor.from_path(DEFAULT_MODEL).info["max_disp"]  # the demo's model's range, from its contract
    assert 0 < raw.min() and raw.max() / 256.0 <= top + 1 / 256
    colour = cv2.imread(str(tmp_path / "demo/0007_000000_color.png"))
    assert colour.shape == gt.shape + (3,)
    assert (tmp_path / "kitti15_dryrun.zip").is_file()


TORCH_COMMANDS = ("stereorisk train", "stereorisk export")  # what the README gives `.[cpu,train]` for


def cpu_only_venv() -> Path:
    """A virtual environment with ``pip install -e ".[cpu]"`` only (the README's install for the
    runtime commands: no torch, no scikit-image), built once per pyproject.toml and kept in the
    temporary folder (editable, so the source it runs is this tree's)."""
    import hashlib
    import tempfile

    key = hashlib.sha256((ROOT / "pyproject.toml").read_bytes() + str(ROOT).encode()).hexdigest()[:16]
    venv = Path(tempfile.gettempdir()) / f"stereorisk-cpu-venv-{key}"
    python = venv / "bin" / "python"
    if not (venv / "ready").is_file():
        shutil.rmtree(venv, ignore_errors=True)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
        r = subprocess.run([str(python), "-m", "pip", "install", "-q", "-e", f"{ROOT}[cpu]"], capture_output=True, text=True,
                           timeout=900)
        assert r.returncode == 0, r.stderr[-3000:]
        (venv / "ready").write_text("ok\n")
    return venv


def test_the_demo_prints_what_the_readme_shows(tmp_path: Path) -> None:
    """Issue 54, point 6: the README's demo output block is what the demo prints, on stdout, line
    for line (the timing aside); what it writes is what .gitignore keeps out of a clone."""
    text = (ROOT / "README.md").read_text()
    shown = re.search(r"It prints what it ran on and wrote:\n\n```text\n(.*?)```", text, flags=re.S).group(1).splitlines()
    demo = next(c for c in readme_commands(("README.md",)) if c.startswith("stereorisk infer") and "--out demo" in c)
    shutil.copytree(ROOT / "samples", tmp_path / "samples")
    exe_dir = str(Path(sys.executable).parent)
    r = subprocess.run(demo, shell=True, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PATH": exe_dir + os.pathsep + os.environ.get("PATH", "")})
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr
    timing = re.compile(r"\d+ ms/frame")
    assert [timing.sub("N ms/frame", ln) for ln in r.stdout.splitlines()] == [timing.sub("N ms/frame", ln) for ln in shown]
    ignored = (ROOT / ".gitignore").read_text().split()
    for written in ("/demo/", "/models/", "/kitti15_dryrun.zip"):  # the README's outputs (models/: docs/export.md)
        assert written in ignored
