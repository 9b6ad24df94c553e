"""The installs: the package's extras bring exactly one onnxruntime build (onnxruntime and
onnxruntime-gpu write the same module and must never be installed together), the runtime sees which
one is installed, and an install with none or with two says what to do in one line."""

from __future__ import annotations

import re
import subprocess
from importlib import metadata
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
from packaging.markers import default_environment  # noqa: E402 - after the tomllib skip
from packaging.requirements import Requirement  # noqa: E402

from stereorisk.runtime import devices  # noqa: E402

from . import fixtures  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "synthetic"
PAIR = [str(SAMPLE / "left" / "0007_000000.png"), str(SAMPLE / "right" / "0007_000000.png")]
# (sys_platform, platform_machine, platform_system) of the machines users install on
PLATFORMS = {"linux-x86_64": ("linux", "x86_64", "Linux"), "linux-aarch64": ("linux", "aarch64", "Linux"),
             "macos-arm64": ("darwin", "arm64", "Darwin"), "windows-amd64": ("win32", "AMD64", "Windows")}
GPU_WHEEL_PLATFORMS = ("linux-x86_64", "windows-amd64")  # where PyPI has onnxruntime-gpu


def requirements(extras: tuple[str, ...], platform: str) -> set[str]:
    """The distribution names ``pip install ".[extras]"`` asks for on ``platform``, the package's own
    extras (``stereorisk[gpu]``) followed, each requirement's marker evaluated by ``packaging``."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    sys_platform, machine, system = PLATFORMS[platform]
    env = {**default_environment(), "sys_platform": sys_platform, "platform_machine": machine, "platform_system": system}
    todo, seen, names = [("", e) for e in ("", *extras)], set(), set()
    while todo:
        extra = todo.pop()[1]
        if extra in seen:
            continue
        seen.add(extra)
        for line in project["optional-dependencies"][extra] if extra else project["dependencies"]:
            req = Requirement(line)
            if req.marker is not None and not req.marker.evaluate(env):
                continue
            if req.name == project["name"]:
                todo += [("", e) for e in req.extras]
            else:
                names.add(req.name)
    return names


def onnxruntime_builds(extras: tuple[str, ...], platform: str) -> set[str]:
    return {n for n in requirements(extras, platform) if n.startswith("onnxruntime")}


@pytest.mark.parametrize("platform", PLATFORMS)
def test_every_install_brings_at_most_one_onnxruntime_build(platform: str) -> None:
    # no runtime build: the base install and the extras that add to a chosen one
    for extras in ((), ("train",), ("openvino",), ("plots",), ("camera",), ("train", "openvino", "plots", "camera")):
        assert onnxruntime_builds(extras, platform) == set(), extras
    cpu_only = {"onnxruntime"}
    gpu = {"onnxruntime-gpu"} if platform in GPU_WHEEL_PLATFORMS else cpu_only
    for extras, want in ((("cpu",), cpu_only), (("cpu", "train"), cpu_only), (("cpu", "openvino"), cpu_only),
                         (("test",), cpu_only), (("gpu",), gpu), (("gpu", "train"), gpu), (("cuda",), gpu),
                         (("cuda", "train"), gpu), (("gpu", "cuda", "openvino"), gpu)):
        assert onnxruntime_builds(extras, platform) == want, (extras, platform)
    assert "torch" not in requirements(("cpu",), platform) | requirements(("gpu",), platform)
    assert "torch" in requirements(("test",), platform)


def test_the_runtime_sees_which_build_is_installed() -> None:
    # Independent reference: the import system's own map of top-level modules to distributions.
    providers = set(metadata.packages_distributions().get("onnxruntime", []))
    normal = {re.sub(r"[-_.]+", "-", p).lower() for p in providers}
    devices.onnxruntime_wheels.cache_clear()
    assert set(devices.onnxruntime_wheels()) == normal and len(normal) == 1, normal


def test_two_onnxruntime_builds_are_refused_in_one_line(monkeypatch) -> None:
    from stereorisk.runtime.predict import Predictor, default_model

    monkeypatch.setattr(devices, "onnxruntime_wheels", lambda: ("onnxruntime", "onnxruntime-gpu"))
    with pytest.raises(devices.DeviceError) as err:
        Predictor.from_path(default_model())  # the shipped .onnx model
    message = str(err.value)
    assert "\n" not in message and "pip uninstall -y onnxruntime onnxruntime-gpu" in message
    assert "stereorisk[cpu]" in message


def run_without_onnxruntime(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    """The CLI with ``import onnxruntime`` failing, as on a base install (``pip install .``)."""
    return fixtures.run_cli_without("onnxruntime", *args, cwd=tmp_path)


def test_an_install_without_onnxruntime_says_which_extra_to_add(tmp_path: Path) -> None:
    # --device cpu is onnxruntime's CPU provider; auto on an Intel CPU with OpenVINO installed runs
    # the model there and needs no onnxruntime (the vendor rule, runtime/devices.py)
    r = run_without_onnxruntime(tmp_path, "infer", *PAIR, "--device", "cpu", "--out", str(tmp_path / "onnx"))
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if "onnxruntime" in ln]
    assert len(lines) == 1 and "pip install 'stereorisk[cpu]'" in lines[0], r.stdout + r.stderr
    assert not (tmp_path / "onnx").exists() or not any((tmp_path / "onnx").iterdir())
    # what needs no onnxruntime still runs there: the classical baseline
    r = run_without_onnxruntime(tmp_path, "infer", *PAIR, "--model", "sgbm", "--out", str(tmp_path / "sgbm"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "sgbm" / "0007_000000_disp.png").is_file()


def test_ci_runs_the_readmes_test_command_after_a_cpu_torch() -> None:
    """Issue 54, point 2: the README's test block installs PyTorch's CPU build first and then runs
    the test command; .ci/run does the same two steps (its torch from the CI mirror), verbatim."""
    readme = (ROOT / "README.md").read_text()
    block = next(b for b in re.findall(r"```bash\n(.*?)```", readme, flags=re.S) if "python -m pytest" in b)
    lines = [ln.strip() for ln in block.strip().splitlines()]
    assert lines[0] == "pip install torch --index-url https://download.pytorch.org/whl/cpu"
    assert lines[1] == 'pip install -e ".[test]" && python -m pytest' and len(lines) == 2
    ci = [ln.strip() for ln in (ROOT / ".ci/run").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    assert ci[-1] == lines[1]  # the README's test command, verbatim, last
    torch_step = next(i for i, ln in enumerate(ci) if "install" in ln and "torch" in ln)
    assert torch_step < len(ci) - 1 and "[test]" not in ci[torch_step]  # PyTorch before the test extra
    # and this install (the one the suite runs in) holds no NVIDIA library: a CPU build of PyTorch
    nvidia = sorted(d.metadata["Name"] for d in metadata.distributions() if d.metadata["Name"].lower().startswith("nvidia"))
    assert not nvidia, nvidia


def test_a_folder_named_like_the_package_shadows_it_and_the_documented_ways_round(tmp_path: Path) -> None:
    """Issue 54, point 7 (docs/install.md): a script next to a folder named ``stereorisk`` (a clone)
    imports that folder as a namespace package; ``python -P`` and another folder name avoid it."""
    import sys

    (tmp_path / "stereorisk" / "stereorisk").mkdir(parents=True)  # a clone: its package one level down
    script = tmp_path / "myscript.py"
    script.write_text("from stereorisk import get_config\nprint(get_config('tiny').max_disp)\n")
    shadowed = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert shadowed.returncode != 0 and "unknown location" in shadowed.stderr
    assert "A folder named `stereorisk` next to your script" in (ROOT / "docs/install.md").read_text()
    safe = subprocess.run([sys.executable, "-P", str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert safe.returncode == 0, safe.stderr
    (tmp_path / "stereorisk").rename(tmp_path / "stereorisk-src")
    renamed = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert renamed.returncode == 0 and renamed.stdout.strip() == safe.stdout.strip(), renamed.stderr
