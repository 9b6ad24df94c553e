"""The code stays readable in pieces (issue 52's bar): no function outside tests longer than 100
lines, none of the command line longer than 80 (a command parses, calls one library function and
prints), no library module over 500 lines. Counted from each file's syntax tree: a function's
lines run from its ``def`` to its last statement, docstring and signature included."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"stereorisk": 100, "export": 100, "cli": 80}  # folder -> longest function allowed (lines)
MAX_MODULE_LINES = 500


def _functions(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node.end_lineno - node.lineno + 1


@pytest.mark.parametrize("folder", sorted(FOLDERS))
def test_no_function_is_longer_than_its_folder_allows(folder: str) -> None:
    limit = FOLDERS[folder]
    long = [f"{path.relative_to(ROOT)}:{name} ({n} lines)" for path in sorted((ROOT / folder).rglob("*.py"))
            for name, n in _functions(path) if n > limit]
    assert not long, f"longer than {limit} lines: {long}"


def test_no_library_module_is_over_500_lines() -> None:
    big = [f"{p.relative_to(ROOT)} ({n} lines)" for p in sorted((ROOT / "stereorisk").rglob("*.py"))
           if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES]
    assert not big, big


def test_the_counter_counts_what_it_claims(tmp_path: Path) -> None:
    """A 101-line function is seen as 101 lines (an independent count: its source's lines)."""
    body = "".join(f"    x{i} = {i}\n" for i in range(100))
    (tmp_path / "m.py").write_text("def f():\n" + body + "\n\ndef g():\n    return 1\n")
    assert dict(_functions(tmp_path / "m.py")) == {"f": 101, "g": 2}
