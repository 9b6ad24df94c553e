"""Pairing by relative path: a literal name with glob characters is the file itself, frames of one
name in several sequence folders stay with their own sequence (and their outputs keep the folder
structure), and ambiguous pairs are refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stereorisk.infer.outputs import output_paths
from stereorisk.pairs import PairError, find_pairs

from . import fixtures


def _img(seed: int, h: int = 40, w: int = 70) -> np.ndarray:
    return fixtures.rgb(np.random.default_rng(seed), h, w)


def test_a_literal_name_with_brackets_is_not_a_pattern(tmp_path: Path) -> None:
    fixtures.write_rgb(tmp_path / "x[1].png", _img(0))
    fixtures.write_rgb(tmp_path / "x1.png", _img(1))  # what the pattern x[1].png would match
    pairs = find_pairs(str(tmp_path / "x[1].png"), str(tmp_path / "x[1].png"))
    assert [(p.left.name, p.right.name) for p in pairs] == [("x[1].png", "x[1].png")]
    assert output_paths(pairs[0], tmp_path / "o", ["png16"])["png16"].name == "x[1]_disp.png"


def test_globs_over_sequences_pair_within_each_sequence_and_keep_folders(tmp_path: Path) -> None:
    # Same frame names in two sequences, and each sequence has its own image size: pairing a
    # left frame with the other sequence's right frame would be a size mismatch.
    for seq, (h, w) in (("seqA", (40, 70)), ("seqB", (48, 80))):
        for i in range(2):
            fixtures.write_rgb(tmp_path / seq / "left" / f"{i:04d}.png", _img(i, h, w))
            fixtures.write_rgb(tmp_path / seq / "right" / f"{i:04d}.png", _img(10 + i, h, w))
    pairs = find_pairs(str(tmp_path / "seq*" / "left" / "*.png"), str(tmp_path / "seq*" / "right" / "*.png"))
    assert [p.key for p in pairs] == ["seqA/0000.png", "seqA/0001.png", "seqB/0000.png", "seqB/0001.png"]
    for p in pairs:
        assert p.left.parts[-3] == p.right.parts[-3] and p.left.name == p.right.name
        assert p.left.parent.name == "left" and p.right.parent.name == "right"
    outs = [output_paths(p, tmp_path / "out", ["png16"])["png16"] for p in pairs]
    assert [o.relative_to(tmp_path / "out").as_posix() for o in outs] == [
        "seqA/0000_disp.png", "seqA/0001_disp.png", "seqB/0000_disp.png", "seqB/0001_disp.png"]


def test_infer_over_sequence_globs_writes_each_sequence_folder(tmp_path: Path, monkeypatch, capsys) -> None:
    import sys

    from stereorisk.cli import app as cli

    ckpt = fixtures.tiny_checkpoint(tmp_path / "tiny.pt")
    for seq, (h, w) in (("seqA", (40, 70)), ("seqB", (48, 80))):
        img = _img(3, h, w)
        fixtures.write_rgb(tmp_path / seq / "left" / "0000.png", img)
        fixtures.write_rgb(tmp_path / seq / "right" / "0000.png", np.roll(img, -2, axis=1))
    monkeypatch.setattr(sys, "argv", ["stereorisk", "infer", str(tmp_path / "seq*/left/*.png"), str(tmp_path / "seq*/right/*.png"),
                                      "--model", str(ckpt), "--out", str(tmp_path / "out"), "--format", "npy"])
    with pytest.raises(SystemExit) as stop:
        cli.main()
    assert stop.value.code in (0, None), capsys.readouterr().err
    assert np.load(tmp_path / "out/seqA/0000_disp.npy").shape == (40, 70)
    assert np.load(tmp_path / "out/seqB/0000_disp.npy").shape == (48, 80)


def test_same_stem_different_suffix_is_refused(tmp_path: Path) -> None:
    for side in ("L", "R"):
        fixtures.write_rgb(tmp_path / side / "a.png", _img(0))
        fixtures.write_rgb(tmp_path / side / "a.bmp", _img(0))
    with pytest.raises(PairError, match="would write the same outputs"):
        find_pairs(str(tmp_path / "L"), str(tmp_path / "R"))
    with pytest.raises(PairError, match="would write the same outputs"):
        find_pairs(str(tmp_path / "L" / "a.*"), str(tmp_path / "R" / "a.*"))
