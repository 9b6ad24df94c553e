"""The package's import graph has no circles, counting imports inside functions too (a local import
hides a circle from the reader, not from the graph). An independent walk: every ``import`` /
``from ... import`` node of every module's syntax tree, resolved to the module it names. The layers
themselves are import-linter's contract in pyproject.toml, run here; the runtime imports no torch."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Installed names of the source folders (pyproject's package-dir mapping).
SOURCES = {"stereorisk": ROOT / "stereorisk", "stereorisk.export": ROOT / "export", "stereorisk.cli": ROOT / "cli"}


def modules() -> dict[str, Path]:
    found = {}
    for package, folder in SOURCES.items():
        for path in folder.rglob("*.py"):
            parts = path.relative_to(folder).with_suffix("").parts
            name = ".".join((package, *parts))
            found[name[: -len(".__init__")] if name.endswith(".__init__") else name] = path
    return found


def imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The package modules ``name`` imports anywhere in its file."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            targets = [f"{module}.{a.name}" if f"{module}.{a.name}" in known else module for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:  # `from pkg.mod import name`: the module itself
                target = target.rpartition(".")[0]
            if target and target != name:
                out.add(target)
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, found, counter = {}, {}, [], set(), [], [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_cycle_finder_finds_a_circle() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles_even_through_function_local_imports() -> None:
    known = modules()
    assert "stereorisk.runtime" in known and "stereorisk.cli.app" in known
    graph = {name: imports(name, path, known) for name, path in known.items()}
    assert graph["stereorisk.nn.checkpoint"] >= {"stereorisk.nn.networks"}  # the walk sees what it should
    assert "stereorisk.runtime.predict" in graph["stereorisk.evaluation.calibrate"]  # a function-local import counts
    assert cycles(graph) == []


def lint_imports(stage: Path, root: Path = ROOT) -> subprocess.CompletedProcess:
    """``lint-imports`` with pyproject's contracts over the tree as it installs: ``stereorisk/`` with
    ``cli/`` and ``export/`` copied in as ``stereorisk/cli`` and ``stereorisk/export`` (import-linter
    finds a package by its folder and cannot follow package-dir's mapping)."""
    import shutil

    skip = shutil.ignore_patterns("__pycache__", "*.onnx", "*.pt", "*.json", "*.txt")
    shutil.copytree(root / "stereorisk", stage / "stereorisk", ignore=skip)
    for name in ("cli", "export"):
        shutil.copytree(root / name, stage / "stereorisk" / name, ignore=skip)
    shutil.copy(root / "pyproject.toml", stage / "pyproject.toml")
    exe = Path(sys.executable).with_name("lint-imports")
    env = {**__import__("os").environ, "PYTHONPATH": str(stage)}
    return subprocess.run([str(exe), "--no-cache"], cwd=stage, capture_output=True, text=True, timeout=300, env=env)


def test_the_layers_contracts_hold_for_library_cli_and_exporters(tmp_path: Path) -> None:
    pytest.importorskip("importlinter")
    r = lint_imports(tmp_path)
    assert r.returncode == 0 and "6 kept, 0 broken" in r.stdout, r.stdout[-3000:] + r.stderr[-2000:]
    for contract in ("stereorisk layers", "runtime modules", "infer modules", "ray modules", "cli commands", "export modules"):
        assert f"{contract} KEPT" in r.stdout


def test_the_staged_lint_sees_a_broken_contract(tmp_path: Path) -> None:
    """The staging is what is checked: a command importing another command breaks the cli contract."""
    pytest.importorskip("importlinter")
    import shutil

    work = tmp_path / "root"
    for name in ("stereorisk", "cli", "export"):
        shutil.copytree(ROOT / name, work / name, ignore=shutil.ignore_patterns("__pycache__", "*.onnx", "*.pt"))
    shutil.copy(ROOT / "pyproject.toml", work / "pyproject.toml")
    (work / "cli" / "doctor.py").write_text((work / "cli" / "doctor.py").read_text() + "\nfrom . import infer  # noqa\n")
    r = lint_imports(tmp_path / "stage", root=work)
    assert r.returncode != 0 and "cli commands BROKEN" in r.stdout, r.stdout[-2000:]
    assert "stereorisk layers KEPT" in r.stdout


def test_the_library_imports_neither_the_cli_nor_the_exporters() -> None:
    known = modules()
    for name, path in known.items():
        if name.startswith(("stereorisk.cli", "stereorisk.export")):
            continue
        above = {t for t in imports(name, path, known) if t.startswith(("stereorisk.cli", "stereorisk.export"))}
        assert not above, (name, above)


def test_the_runtime_imports_no_torch_at_module_level() -> None:
    """What a robot installs: every runtime module and the camera side import with torch absent."""
    names = [n for n in modules() if n.startswith(("stereorisk.runtime", "stereorisk.camera"))]
    code = "import sys; sys.modules['torch'] = None\nimport importlib\n" + "".join(
        f"importlib.import_module({n!r})\n" for n in names)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


def test_predictor_is_importable_from_the_package_without_torch() -> None:
    """``from stereorisk import Predictor`` (issue 52, point 7): lazily, with torch unimportable, and
    ``Predictor.from_path()`` opens the shipped model."""
    code = ("import sys; sys.modules['torch'] = None\nimport stereorisk\nassert 'stereorisk.runtime.predict' not in sys.modules\n"
            "from stereorisk import Predictor\nassert 'Predictor' in stereorisk.__all__\n"
            "p = Predictor.from_path()\nprint(p.info['model'])\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("default.onnx")


if __name__ == "__main__":  # `python tests/test_imports.py`: the contracts, as the test runs them
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        result = lint_imports(Path(tmp))
    print(result.stdout[result.stdout.find("Contracts"):] if "Contracts" in result.stdout else result.stdout + result.stderr)
    sys.exit(result.returncode)


CAMERA_MODULES = {"__init__", "calibration", "rig", "rigfiles", "views", "doctor"}  # cameras: calibrations, rigs, their views, checks


def test_camera_holds_no_inference_module() -> None:
    """Inference moved up to stereorisk.infer; what stayed in camera/ under an old name only forwards
    (a module __getattr__, nothing defined or imported at the top but the forwarder)."""
    for path in sorted((ROOT / "stereorisk" / "camera").rglob("*.py")):
        if path.stem in CAMERA_MODULES:
            continue
        tree = ast.parse(path.read_text())
        body = [n for n in tree.body if not (isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant))]
        imports = [n for n in body if isinstance(n, (ast.Import, ast.ImportFrom))]
        assert [getattr(n, "module", None) for n in imports] == ["stereorisk.moved"], path
        assert len(body) == 2 and isinstance(body[1], ast.Assign) and body[1].targets[0].id == "__getattr__", path


@pytest.mark.parametrize("old, name, new", [
    ("stereorisk.camera.infer", "find_pairs", "stereorisk.pairs"),
    ("stereorisk.camera.infer", "run_pairs", "stereorisk.infer.loop"),
    ("stereorisk.camera.processing", "PairProcessor", "stereorisk.infer.processing"),
    ("stereorisk.camera.video", "ColourVideo", "stereorisk.infer.outputs"),
    ("stereorisk.camera.cluster", "ClusterJob", "stereorisk.infer.ray"),
    ("stereorisk.camera.rig", "read_rig", "stereorisk.camera.rigfiles"),
    ("stereorisk.evaluation.submit", "validate_zip", "stereorisk.evaluation.kitti"),
    ("stereorisk.evaluation.leaderboard", "validate_zip", "stereorisk.evaluation.middlebury_eth3d"),
])
def test_moved_names_keep_their_old_path_for_a_release(old: str, name: str, new: str) -> None:
    import importlib

    with pytest.warns(DeprecationWarning, match=f"{old}.{name} moved to {new}"):
        got = getattr(importlib.import_module(old), name)
    assert got is getattr(importlib.import_module(new), name)
    with pytest.raises(AttributeError):
        getattr(importlib.import_module(old), "no_such_name")
