"""One error model (issue 52, point 5): every exception class of the package derives from
StereoRiskError, the CLI prints only those (and the file system's) as a user's one-line error, and
anything else reads as a bug: one line that says so, exit code 70, the traceback with STEREORISK_DEBUG=1."""

from __future__ import annotations

import ast
import importlib
import inspect
import sys
from pathlib import Path

import pytest

from stereorisk.errors import StereoRiskError, one_line
from tests.test_imports import SOURCES, modules

# except clauses of the CLI that may name ValueError: turning a user's text into a number
# (int("x") raises ValueError, which is what is being asked), never a library call.
PARSERS = {"parse_recipe_value", "parse_size"}


def _defined_exceptions(name: str) -> list[type]:
    module = importlib.import_module(name)
    return [c for _, c in inspect.getmembers(module, inspect.isclass)
            if issubclass(c, BaseException) and c.__module__ == name]


def test_every_exception_class_of_the_package_derives_from_stereoriskerror() -> None:
    found, foreign = [], []
    for name, path in modules().items():
        if "class " not in path.read_text():
            continue
        for cls in _defined_exceptions(name):
            found.append(cls)
            if not issubclass(cls, StereoRiskError):
                foreign.append(f"{name}.{cls.__name__}")
    assert len(found) >= 20, [c.__name__ for c in found]  # the walk saw the package's error classes
    assert not foreign, foreign


def test_old_catches_keep_working() -> None:
    """Code written against earlier releases caught ValueError (and RuntimeError for devices and exports)."""
    from stereorisk.export.exporters import ExportError
    from stereorisk.runtime import DeviceError

    assert issubclass(StereoRiskError, ValueError)
    assert issubclass(DeviceError, RuntimeError) and issubclass(ExportError, RuntimeError)


def test_the_cli_catches_no_bare_valueerror_or_exception() -> None:
    """Only main() may catch Exception (to report a bug); ValueError only where text becomes a number."""
    offenders = []
    for path in sorted(SOURCES["stereorisk.cli"].rglob("*.py")):
        tree = ast.parse(path.read_text())
        for fn in (n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))):
            for handler in (n for n in ast.walk(fn) if isinstance(n, ast.ExceptHandler)):
                caught = handler.type
                names = {ast.unparse(e) for e in (caught.elts if isinstance(caught, ast.Tuple) else [caught])} if caught else {"<bare>"}
                if "Exception" in names or "<bare>" in names or "BaseException" in names:
                    if (path.name, fn.name) not in {("app.py", "main"), ("app.py", "_run_app")}:
                        offenders.append(f"{path.name}:{handler.lineno} {fn.name} catches {names}")
                if "ValueError" in names and fn.name not in PARSERS:
                    offenders.append(f"{path.name}:{handler.lineno} {fn.name} catches {names}")
    assert not offenders, offenders


def _main(argv: list[str], monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> tuple[int, str]:
    from stereorisk.cli import app as app_module

    monkeypatch.setattr(sys, "argv", ["stereorisk", *argv])
    with pytest.raises(SystemExit) as exit_info:
        app_module.main()
    return exit_info.value.code, capsys.readouterr().err


def test_an_internal_bug_is_reported_as_a_bug_not_as_a_user_error(monkeypatch, capsys, tmp_path: Path) -> None:
    import stereorisk.io

    def broken(*args, **kwargs):
        return {}["a key the code forgot"]  # a KeyError: nothing the user did

    monkeypatch.delenv("STEREORISK_DEBUG", raising=False)
    monkeypatch.setattr(stereorisk.io, "write_image", broken)  # after the output folders were made
    code, err = _main(["synthetic", "--out", str(tmp_path / "s"), "--count", "1", "--size", "32x64"], monkeypatch, capsys)
    assert code == 70
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "a bug in stereorisk" in lines[0] and "KeyError" in lines[0], err
    assert "Traceback" not in err and "STEREORISK_DEBUG=1" in lines[0]
    assert not (tmp_path / "s").exists()  # the folder the failed run created is gone again

    monkeypatch.setenv("STEREORISK_DEBUG", "1")  # the traceback, for the report
    monkeypatch.setattr(sys, "argv", ["stereorisk", "synthetic", "--out", str(tmp_path / "s"), "--count", "1", "--size", "32x64"])
    from stereorisk.cli import app as app_module

    with pytest.raises(KeyError):
        app_module.main()


def test_a_library_error_is_one_line_with_exit_code_1(monkeypatch, capsys, tmp_path: Path) -> None:
    import stereorisk.data

    def refused(*args, **kwargs):
        raise StereoRiskError("the scene cannot be drawn at that size; pass a larger --size\n(a second line nobody needs)")

    monkeypatch.delenv("STEREORISK_DEBUG", raising=False)
    monkeypatch.setattr(stereorisk.data, "SyntheticStereo", refused)
    code, err = _main(["synthetic", "--out", str(tmp_path / "s"), "--count", "1", "--size", "32x64"], monkeypatch, capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 1 and len(lines) == 1, err
    assert "pass a larger --size" in lines[0] and "bug" not in lines[0] and "second line" not in lines[0]


def test_one_line_takes_the_first_or_last_nonempty_line() -> None:
    assert one_line(ValueError("\n  first  \nsecond\n")) == "first"
    assert one_line(ValueError("first\n\nlast reason \n"), last=True) == "last reason"
    assert one_line(KeyError()) == "KeyError" and one_line(ValueError("x" * 500)) == "x" * 200


def test_the_old_messages_path_warns_and_still_works() -> None:
    sys.modules.pop("stereorisk.messages", None)
    with pytest.warns(DeprecationWarning, match="stereorisk.errors"):
        from stereorisk.messages import one_line as old
    assert old is one_line

