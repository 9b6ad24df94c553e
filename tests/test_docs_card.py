"""Every figure the docs quote about the shipped model is the card's (issue 51, point 6): the regions
``docs/card_figures.py`` owns hold exactly what it makes from ``stereorisk/models/default.json``, a
changed figure in the card makes them stale, and the ``--help`` texts that name the shipped model's
range agree with the card."""

from __future__ import annotations

import copy
import importlib.util
import json
import re
from pathlib import Path

import pytest

from typer.testing import CliRunner

from stereorisk.cli.app import app

ROOT = Path(__file__).resolve().parent.parent


def _figures():
    spec = importlib.util.spec_from_file_location("card_figures", ROOT / "docs" / "card_figures.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _card() -> dict:
    return json.loads((ROOT / "stereorisk" / "models" / "default.json").read_text())


def test_every_card_region_of_the_docs_matches_the_card() -> None:
    figures = _figures()
    pages = figures.shipped_pages()
    assert {rel for rel, _, _ in pages} >= set(figures.PAGES["default"])
    for rel, makers, card in pages:
        text = (ROOT / rel).read_text()
        _, changed = figures.render(text, makers, card, rel, figures.foreign_regions(rel, makers))
        assert not changed, f"{rel}: {changed} differ from the card; run python docs/card_figures.py"


# a docs/shipped_speed.py run as training/model_card.py --speed keeps it (default first, ms)
SPEED = {"command": "python docs/shipped_speed.py default=stereorisk/models/default.onnx fast=stereorisk/models/fast.onnx",
         "files": {"default": "stereorisk/models/default.onnx", "fast": "stereorisk/models/fast.onnx"},
         "cpu": "AuthenticAMD family 26 model 2 stepping 1", "cpu_name": "AMD EPYC", "cores": 2, "date": "2026-12-25",
         "repeats": 5, "rows": [{"model": m, "runtime": rt, "size": sz, "ms": ms} for m, rt, sz, ms in (
             ("default", "onnxruntime", "kitti 384x1248", 2000.0), ("default", "openvino fp32", "kitti 384x1248", 1000.0),
             ("default", "onnxruntime", "vga 480x640", 1500.0), ("default", "openvino fp32", "vga 480x640", 800.0),
             ("this", "onnxruntime", "kitti 384x1248", 300.0), ("this", "openvino fp32", "kitti 384x1248", 250.0),
             ("this", "onnxruntime", "vga 480x640", 150.0), ("this", "openvino fp32", "vga 480x640", 160.0))]}


def test_the_fast_models_speed_is_quoted_from_its_card() -> None:
    # ratios by hand: 300/2000 0.15, 250/1000 0.25, 150/1500 0.10, 160/800 0.20; 1000/250 = 4.0 frames/s
    figures = _figures()
    card = {"speed": SPEED}
    assert figures.readme_fast_speed(card) == ("0.10-0.25x the default model's time with its risk and interval "
                                               "(4.0 frames/s at 384x1248 on OpenVINO, 2-core AMD EPYC)")
    assert figures.infer_fast_speed(card) == "0.10-0.25x the default's time"
    text = figures.model_card_speed(card)
    assert "250 against 1,000 ms on OpenVINO fp32, 300 against 2,000 ms on onnxruntime" in text and SPEED["command"] in text
    if (ROOT / "stereorisk" / "models" / "fast.json").is_file():  # the shipped card has the section the pages quote
        shipped = json.loads((ROOT / "stereorisk" / "models" / "fast.json").read_text())
        assert figures.infer_fast_speed(shipped) in (ROOT / "docs" / "infer.md").read_text()


def test_the_card_keeps_a_speed_run_of_the_default_and_this_model_only() -> None:
    spec = importlib.util.spec_from_file_location("model_card", ROOT / "training" / "model_card.py")
    card = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(card)
    run = {**SPEED, "files": {"default": "stereorisk/models/default.onnx", "old": "/tmp/fast.onnx",
                              "new": "stereorisk/models/fast.onnx"},
           "rows": [{"model": m, "runtime": "onnxruntime", "size": "vga 480x640", "ms": ms, "vs default": ms / 100}
                    for m, ms in (("default", 100.0), ("old", 90.0), ("new", 10.0))]}
    kept = card.speed_section(run, "fast.onnx")
    assert [(r["model"], r["ms"]) for r in kept["rows"]] == [("default", 100.0), ("this", 10.0)]
    assert set(kept["rows"][0]) == {"model", "runtime", "size", "ms"} and kept["cpu"] == SPEED["cpu"]
    for bad in ({"fast": "stereorisk/models/fast.onnx", "default": "stereorisk/models/default.onnx"},
                {"default": "stereorisk/models/default.onnx", "other": "x.onnx"}):
        with pytest.raises(SystemExit, match="--speed"):
            card.speed_section({**run, "files": bad}, "fast.onnx")


def test_a_second_models_page_quotes_its_own_card(tmp_path: Path) -> None:
    """The fast model's page (issue 56) is made by the same makers from its own card: its file name
    and figures are that card's, and a page that quotes a card that does not ship is an error."""
    figures = _figures()
    fast = copy.deepcopy(_card())
    fast["files"]["onnx"] = "fast.onnx"
    fast["eval"]["rows"]["risk"]["metrics"]["all"]["EPE"] = 7.77
    fast["risk"]["held_out"]["max_risk"]["0.5"] = {"density": 0.0, "EPE": None}  # a threshold that keeps no pixel
    fast["speed"] = SPEED
    makers = figures.PAGES["fast"]["docs/model-card-fast.md"]
    page = "\n\n".join(f"<!-- card:{name} -->\nold\n<!-- /card -->" for name in makers)
    out, changed = figures.render(page, makers, fast, "fast page")
    assert sorted(changed) == sorted(makers) and set(figures.MODEL_CARD) < set(makers)
    assert "`fast.json`, `risk`" in out and "`default.json`" not in out
    assert "| 7.77 |" in out  # the synthetic table's EPE All is the fast card's
    assert re.search(r"\| pixels kept \| 0(\.0)? % \|", out) and "| EPE of what is kept | - |" in out
    (tmp_path / "default.json").write_text(json.dumps(_card()))
    if (ROOT / "docs" / "model-card-fast.md").is_file():  # once fast ships, its page needs its card
        with pytest.raises(SystemExit, match="fast.json"):
            figures.shipped_pages(tmp_path)
        (tmp_path / "fast.json").write_text(json.dumps(fast))
        assert [rel for rel, _, _ in figures.shipped_pages(tmp_path)] == [*figures.PAGES["default"], *figures.PAGES["fast"]]
    else:
        assert [rel for rel, _, _ in figures.shipped_pages(tmp_path)] == list(figures.PAGES["default"])


def test_a_figure_that_differs_from_the_card_is_found() -> None:
    figures = _figures()
    card = _card()
    text = (ROOT / "README.md").read_text()
    epe = card["eval"]["rows"]["risk"]["metrics"]["all"]["EPE"]
    assert f"{epe:.2f}" in text  # the README quotes the card's synthetic EPE
    other = copy.deepcopy(card)
    other["eval"]["rows"]["risk"]["metrics"]["all"]["EPE"] = epe + 0.5
    makers = figures.PAGES["default"]["README.md"]
    foreign = figures.foreign_regions("README.md", makers)  # the fast model's speed, from its own card
    _, changed = figures.render(text, makers, other, "README.md", foreign)
    assert changed == ["readme-accuracy"]
    # and a region edited by hand is stale against the card it was made from
    edited = re.sub(r"(<!-- card:readme-accuracy -->.*?)\d\.\d\d", r"\g<1>9.99", text, count=1, flags=re.S)
    assert figures.render(edited, makers, card, "README.md", foreign)[1] == ["readme-accuracy"]
    with pytest.raises(SystemExit, match="no maker"):  # a region no card owns is an error, not skipped
        figures.render(text, makers, card, "README.md")


def test_help_texts_quote_the_shipped_models_range() -> None:
    top = _card()["range_px"][1]
    r = CliRunner().invoke(app, ["doctor", "--help"])
    assert r.exit_code == 0
    flat = " ".join(re.sub(r"[│╭╮╰╯─]", " ", r.output).split())  # rich wraps help inside a panel
    quoted = re.search(r"the shipped model and the paper's: (\d+)", flat)
    assert quoted and float(quoted.group(1)) == top, r.output
