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
        _, changed = figures.render(text, makers, card, rel)
        assert not changed, f"{rel}: {changed} differ from the card; run python docs/card_figures.py"


def test_a_second_models_page_quotes_its_own_card(tmp_path: Path) -> None:
    """The fast model's page (issue 56) is made by the same makers from its own card: its file name
    and figures are that card's, and a page that quotes a card that does not ship is an error."""
    figures = _figures()
    fast = copy.deepcopy(_card())
    fast["files"]["onnx"] = "fast.onnx"
    fast["eval"]["rows"]["risk"]["metrics"]["all"]["EPE"] = 7.77
    fast["risk"]["held_out"]["max_risk"]["0.5"] = {"density": 0.0, "EPE": None}  # a threshold that keeps no pixel
    page = "\n\n".join(f"<!-- card:{name} -->\nold\n<!-- /card -->" for name in figures.MODEL_CARD)
    out, changed = figures.render(page, figures.PAGES["fast"]["docs/model-card-fast.md"], fast, "fast page")
    assert sorted(changed) == sorted(figures.MODEL_CARD)
    assert "`fast.json`, `risk`" in out and "`default.json`" not in out
    assert "| 7.77 |" in out  # the synthetic table's EPE All is the fast card's
    assert re.search(r"\| pixels kept \| 0(\.0)? % \|", out) and "| EPE of what is kept | - |" in out
    (tmp_path / "default.json").write_text(json.dumps(_card()))
    if (ROOT / "docs" / "model-card-fast.md").is_file():  # once fast ships, its page needs its card
        with pytest.raises(SystemExit, match="fast.json"):
            figures.shipped_pages(tmp_path)
        (tmp_path / "fast.json").write_text(json.dumps(fast))
        assert [rel for rel, _, _ in figures.shipped_pages(tmp_path)] == [*figures.PAGES["default"], "docs/model-card-fast.md"]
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
    _, changed = figures.render(text, figures.PAGES["default"]["README.md"], other, "README.md")
    assert changed == ["readme-accuracy"]
    # and a region edited by hand is stale against the card it was made from
    edited = re.sub(r"(<!-- card:readme-accuracy -->.*?)\d\.\d\d", r"\g<1>9.99", text, count=1, flags=re.S)
    assert figures.render(edited, figures.PAGES["default"]["README.md"], card, "README.md")[1] == ["readme-accuracy"]


def test_help_texts_quote_the_shipped_models_range() -> None:
    top = _card()["range_px"][1]
    r = CliRunner().invoke(app, ["doctor", "--help"])
    assert r.exit_code == 0
    flat = " ".join(re.sub(r"[│╭╮╰╯─]", " ", r.output).split())  # rich wraps help inside a panel
    quoted = re.search(r"the shipped model and the paper's: (\d+)", flat)
    assert quoted and float(quoted.group(1)) == top, r.output
