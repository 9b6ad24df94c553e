"""Issue 52, point 5: library messages name parameters, the CLI's one table (cli/flags.py) maps them
to flags. Checked against the source (every message string of ``stereorisk/``), against the typer
app (each flag of the table is an option of some command) and end to end (a library error read from
Python names the parameter; the same error on the terminal names the flag)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
import typer

from cli.app import app
from cli.flags import FLAGS, as_flags

ROOT = Path(__file__).resolve().parents[1]
NAMED = re.compile(r"(?<!`)`([a-z][a-z0-9_]*(?:=[A-Za-z0-9]+)?)`(?!`)")
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
# A command line quoted in a message is a command, not a parameter: 'stereorisk export --onnx',
# '(infer --calib FILE)', 'ray start --head'; as is the manifest's kind written into its file.
COMMAND = re.compile(r"'(?:stereorisk|ray|pip|rerun|ros2) [^']*'?|(?<![\w-])(?:stereorisk )?(?:infer|export|train|eval|submit|"
                     r"validate|doctor|calibrate)(?: [a-z0-9]+)? --[^);]*")
KEPT = {"stereorisk infer --ray manifest",  # MANIFEST_KIND: a file format's identifier
        "--calibrate-risk", "--calibrate-interval"}  # the flag of a quoted 'stereorisk export --weights FLAG'


def _message_strings() -> list[tuple[str, int, str]]:
    """Every string constant of ``stereorisk/`` and ``export/`` (the library) that is not a docstring (f-strings' literal parts,
    joined per f-string, so a command split by a placeholder stays one piece)."""
    found = []
    for path in sorted([*(ROOT / "stereorisk").rglob("*.py"), *(ROOT / "export").rglob("*.py")]):
        tree = ast.parse(path.read_text())
        docs = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.body:
                first = node.body[0]
                if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                    docs.add(id(first.value))
        for node in ast.walk(tree):
            if isinstance(node, ast.JoinedStr):
                parts = [v.value if isinstance(v, ast.Constant) else "{}" for v in node.values]
                found.append((str(path.relative_to(ROOT)), node.lineno, "".join(parts)))
                docs.update(id(v) for v in node.values)
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
                found.append((str(path.relative_to(ROOT)), node.lineno, node.value))
    return found


def test_no_library_message_names_a_flag_outside_a_quoted_command() -> None:
    strings = _message_strings()
    assert len(strings) > 1000  # the scan sees the library
    bad = [(f, n, s[:90]) for f, n, s in strings if s not in KEPT and FLAG.search(COMMAND.sub("", s))]
    assert not bad, bad


def test_every_parameter_a_message_names_has_its_flag_and_the_table_has_no_dead_entry() -> None:
    named = {m for _, _, s in _message_strings() for m in NAMED.findall(s)}
    assert named - set(FLAGS) == set()  # a name the terminal would print in backticks
    assert set(FLAGS) - named == set()  # an entry no message uses


def test_each_flag_of_the_table_is_an_option_of_a_command() -> None:
    cli = typer.main.get_command(app)
    options = set()
    stack = [cli]
    while stack:
        cmd = stack.pop()
        stack.extend(getattr(cmd, "commands", {}).values())
        for param in cmd.params:
            options.update(param.opts + param.secondary_opts)
    for name, flag in FLAGS.items():
        option = flag.split()[0].split("=")[0]
        assert option in options, (name, flag)
    assert FLAGS["check=False"] == "--no-check" and "--no-check" in options


def test_as_flags_writes_the_flags_of_named_parameters_only() -> None:
    assert as_flags("pass `force` to overwrite or choose another `out`") == "pass --force to overwrite or choose another --out"
    assert as_flags("`formats` depth needs `calib` FILE; `check=False` skips") == "--format depth needs --calib FILE; --no-check skips"
    assert as_flags("use `amp=bf16`; lower `lr` (or `clip`)") == "use --set amp=bf16; lower --lr (or --set clip)"
    for kept in ("`my_file` is not a parameter", "``force`` in reST", "no backticks --out", "'stereorisk export --onnx'"):
        assert as_flags(kept) == kept


def test_a_library_error_names_the_parameter_and_the_terminal_the_flag(tmp_path: Path, monkeypatch, capsys) -> None:
    from stereorisk.infer.request import InferRequest, InferUsageError, plan_infer

    from .test_bad_inputs import run_cli

    cv2 = pytest.importorskip("cv2")
    import numpy as np

    img = np.full((64, 96, 3), 128, np.uint8)
    for name in ("l.png", "r.png"):
        assert cv2.imwrite(str(tmp_path / name), img)
    (tmp_path / "clip.mp4").write_text("in the way")
    with pytest.raises(InferUsageError) as caught:
        plan_infer(InferRequest(str(tmp_path / "l.png"), str(tmp_path / "r.png"), video=tmp_path / "clip.mp4",
                                out=str(tmp_path / "o")))
    assert "pass `force` to overwrite or choose another `video`" in str(caught.value)
    rc, out, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--model", "sgbm",
                           "--video", str(tmp_path / "clip.mp4"), "--out", str(tmp_path / "o"))
    assert rc == 1 and "pass --force to overwrite or choose another --video" in err and "`" not in err, err
