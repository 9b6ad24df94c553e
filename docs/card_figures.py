"""Every figure the docs quote about a shipped model, generated from its card
(``stereorisk/models/<name>.json``: ``default.json`` and ``fast.json``),
so that no page can describe another model than the one that ships (issue 51, point 6).

Each page marks the text this script owns with ``<!-- card:NAME -->`` ... ``<!-- /card -->`` (on
one line or around a block); everything between the markers is replaced by the region's text made
from the card. Usage, from the repository root, after a new card::

    python docs/card_figures.py            # rewrite the regions of README.md and docs/*.md
    python docs/card_figures.py --check    # exit 1 naming each region that differs (tests/test_docs_card.py)

:data:`PAGES` says which card each page quotes; a card that is not shipped has no pages (a page
that quotes a missing card is an error).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT / "stereorisk" / "models"
sys.path.insert(0, str(ROOT / "training"))
from model_card import metrics_table  # noqa: E402 - the card's own table layout, from training/

REGION = re.compile(r"<!-- card:(?P<name>[a-z0-9-]+) -->(?P<body>.*?)<!-- /card -->", re.S)


def _file(card: dict) -> str:
    """The card's own file name (``default.json``), from the export it describes."""
    return Path(card["files"]["onnx"]).with_suffix(".json").name


def _pct(v: float) -> str:
    return f"{v:.1f} %"


def _quantiles(card: dict) -> list[float]:
    """The quantile levels an export of the card serves: both ends of each level of its interval table."""
    levels = [row[0] for row in card["interval"]["fit"]["levels"]]
    return [q for lv in levels for q in (round(0.5 * (1 - lv), 4), round(0.5 * (1 + lv), 4))]


def readme_accuracy(card: dict) -> str:
    ev, ph = card["eval"], card["eval_photopairs"]
    syn, photo = ev["rows"], ph["rows"]
    same = all(round(syn["risk"]["metrics"]["all"][m], 2) == round(syn["onnx"]["metrics"]["all"][m], 2)
               for m in ("EPE", "bad-2")) if "onnx" in syn else False
    label = "L1 risk (the paper's head; .pt and ONNX alike)" if same else "L1 risk (the paper's head, .pt)"

    def cells(rows: dict, key: str) -> str:
        if key not in rows:
            return " | "
        m = rows[key]["metrics"]["all"]
        return f"{m['EPE']:.2f} | {_pct(m['bad-2'])}"

    lines = [f"On {ev['scenes']} held-out scenes of each kind at {ev['size']} and on one real pair "
             "([model card](docs/model-card.md)):", "",
             "| model / head | synthetic EPE All px | synthetic bad-2 | photo pairs EPE All px | photo pairs bad-2 |",
             "|---|---:|---:|---:|---:|",
             f"| {label} | {cells(syn, 'risk')} | {cells(photo, 'risk')} |"]
    if not same and "onnx" in syn:
        lines.append(f"| L1 risk, ONNX | {cells(syn, 'onnx')} | |")
    lines += [f"| expectation (soft-argmin, same weights) | {cells(syn, 'expectation')} | {cells(photo, 'expectation')} |",
              f"| OpenCV StereoSGBM (range fitted per pair, holes filled) | {cells(syn, 'sgbm')} | {cells(photo, 'sgbm')} |",
              "", _real_sentence(card, "Middlebury's Motorcycle")]
    return "\n".join(lines)


def _real_sentence(card: dict, name: str) -> str:
    m, s = card["real"]["model"], card["real"]["sgbm"]
    pr = card["risk_on_pairs"]["motorcycle"]
    return (f"On a real pair, {name} (741x500): EPE {m['EPE']:.2f} px against a fitted SGBM's {s['EPE']:.2f} px, "
            f"bad-2 {_pct(m['bad-2'])} against {_pct(s['bad-2'])}, phantom near points {m['phantom_pct']:.2f} %. "
            f"Its risk map ranks the pixels there: the lower-risk half has an EPE of {pr['lower_half_epe']:.2f} px, "
            f"{pr['lower_half_ratio']:.2f}x the whole map's {pr['EPE']:.2f} px.")


def library_threshold(card: dict) -> str:
    held = card["risk"]["held_out"]
    kept, sample = held["max_risk"], card["risk_on_pairs"]["sample"]
    s1, s3 = sample["max_risk"]["1"], sample["max_risk"]["3"]

    def epe(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f} px"

    return (f"On the card's {held['scenes']} held-out synthetic scenes `risk <= 1` keeps {kept['1']['density']:.0f} % of "
            f"the pixels with an EPE of {kept['1']['EPE']:.2f} px, `risk <= 3` {kept['3']['density']:.0f} % with "
            f"{kept['3']['EPE']:.2f} px ({held['mean_error_px']:.2f} px over all). Scenes differ: on the sample pair "
            f"above (256x512), `risk <= 3` keeps {s3['density']:.0f} % of the pixels, whose EPE is {epe(s3['EPE'])} "
            f"against {sample['EPE']:.2f} px over all, and `risk <= 1` keeps {s1['density']:.0f} % ({epe(s1['EPE'])}).")


def infer_levels(card: dict) -> str:
    return "the shipped model: " + ", ".join(f"{q:g}" for q in _quantiles(card))


def evaluation_levels(card: dict) -> str:
    levels = [row[0] for row in card["interval"]["fit"]["levels"]]
    other = next((lv for lv in levels if abs(lv - 0.8) < 1e-9), levels[0])
    top = max(q for q in _quantiles(card) if q < 0.99)
    return f"the shipped model: `infer --interval {other:g}`, `--quantile {top:g}`"


def model_card_synthetic(card: dict) -> str:
    ev = card["eval"]["rows"]
    lines = metrics_table(ev)
    bands = ev["risk"]["bands"]["all"]
    lines += ["", "| EPE px / bad-3 % by ground-truth disparity, All | "
              + " | ".join(f"{b} px ({bands[b]['share']:.0f} % of pixels)" for b in bands) + " |",
              "|---|" + "---:|" * len(bands)]
    for r in ev.values():
        got = r["bands"].get("all", {})
        if r["label"].startswith("L1 risk (.pt, the paper") or "ONNX" in r["label"]:
            continue  # the same weights and head as the first row, within rounding
        lines.append(f"| {r['label']} | " + " | ".join(f"{got[b]['EPE']:.2f} / {got[b]['bad-3']:.1f} %" for b in bands) + " |")
    risk, sgbm = ev["risk"]["metrics"]["all"], ev["sgbm"]["metrics"]["all"]
    worst = max(bands, key=lambda b: bands[b]["EPE"])
    lines += ["", f"The L1-risk head beats the fair SGBM (`--model sgbm`: its range fitted to each pair, mode and block "
              f"chosen on held-out scenes, `docs/sgbm.md`) by {sgbm['EPE'] / risk['EPE']:.1f}x in EPE All and "
              f"{sgbm['bad-2'] / risk['bad-2']:.1f}x in bad-2 All; its weakest band is {worst} px "
              f"({bands[worst]['share']:.0f} % of the pixels, EPE {bands[worst]['EPE']:.1f} px)."]
    return "\n".join(lines)


def model_card_photopairs(card: dict) -> str:
    ph = card["eval_photopairs"]
    return "\n".join([f"On {ph['scenes']} held-out **photo pairs** (pairs made from single photographs, seed {ph['seed']}, "
                      f"{ph['size']}, `stereorisk eval photopairs`; the pairs are synthetic, their photographs real):", "",
                      *metrics_table(ph["rows"])])


def model_card_real(card: dict) -> str:
    real, pairs = card["real"], card["risk_on_pairs"]
    lines = [f"| {real['pair']} | EPE px | bad-1 | bad-2 | bad-3 | phantom share |", "|---|---:|---:|---:|---:|---:|"]
    for name in ("model", "sgbm"):
        r = real[name]
        label = "this model" if name == "model" else \
            f"OpenCV StereoSGBM (range fitted to the pair: 0-{', '.join(map(str, r.get('sgbm_ranges', [])))} px)"
        lines.append(f"| {label} | {r['EPE']:.2f} | {_pct(r['bad-1'])} | {_pct(r['bad-2'])} | {_pct(r['bad-3'])} | "
                     f"{r['phantom_pct']:.2f} % |")
    m, s = real["model"], real["sgbm"]
    verdict = "below" if m["bad-2"] < s["bad-2"] else "not below"
    lines += ["", f"Bad-2 is {verdict} the scene-tuned SGBM's ({_pct(m['bad-2'])} against {_pct(s['bad-2'])}; EPE "
              f"{m['EPE']:.2f} against {s['EPE']:.2f} px). The calibrated risk map on this pair and on the README's "
              f"sample pair (`{pairs['model']}`, as `infer` runs it):", "",
              "| pair | EPE px | lower-risk half: EPE (x whole map) | largest share of one risk value | "
              "`--max-risk 1` keeps / EPE | `--max-risk 2` | `--max-risk 3` |", "|---|---:|---:|---:|---:|---:|---:|"]
    for key, title in (("sample", "README sample pair (synthetic, 256x512)"), ("motorcycle", "Motorcycle (real, 741x500)")):
        p = pairs[key]
        kept = [p["max_risk"][t] for t in ("1", "2", "3")]
        cells = [f"{k['density']:.1f} % / " + ("-" if k["EPE"] is None else f"{k['EPE']:.2f} px") for k in kept]
        lines.append(f"| {title} | {p['EPE']:.2f} | {p['lower_half_epe']:.2f} ({p['lower_half_ratio']:.2f}x) | "
                     f"{p['top_value_share_pct']:.2f} % | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def model_card_risk(card: dict) -> str:
    r = card["risk"]
    fit, held, table = r["fit"], r["held_out"], r["risk_table"]
    kept = held["max_risk"]  # a threshold below every pixel's risk keeps none: no EPE (None), shown as "-"
    ts = sorted(kept, key=float)
    photos = f" and {fit['photo_pairs']} photo pairs" if fit.get("photo_pairs") else ""
    lines = [f"**Its risk map** (`{_file(card)}`, `risk`): fitted on {fit['scenes']} held-out synthetic scenes{photos} "
             f"(seed {fit['seed']}, none of training, selection or this card's), where the raw mean risk was "
             f"{fit['mean_risk_raw_px']:.2f} px against a mean error of {fit['mean_error_px']:.2f} px. The export carries "
             f"the strictly increasing map from raw risk to the mean absolute error there ({table['knots']} knots, "
             f"{table['expected_error_px'][0]:.2f} px at raw {table['raw_px'][0]:.2f} px up to "
             f"{table['expected_error_px'][1]:.1f} px; `risk_scale` {r['risk_scale']:.2f} for older runtimes), so the "
             f"calibrated risk ranks pixels as the raw risk does. On this card's {held['scenes']} scenes the calibrated "
             f"mean risk is {held['mean_risk_calibrated_px']:.2f} px against a mean error of {held['mean_error_px']:.2f} px, "
             "and what `--max-risk T` keeps:", "",
             "| `--max-risk` | " + " | ".join(f"{float(t):g} px" for t in ts) + " | (all) |",
             "|---|" + "---:|" * (len(ts) + 1),
             "| pixels kept | " + " | ".join(_pct(kept[t]["density"]) for t in ts) + " | 100 % |",
             "| EPE of what is kept | " + " | ".join("-" if kept[t]["EPE"] is None else f"{kept[t]['EPE']:.2f} px" for t in ts)
             + f" | {held['mean_error_px']:.2f} px |", ""]
    rel = held.get("reliability") or []
    pairs = ", ".join(f"{b['mean_risk']:.2f} -> {b['mean_error']:.2f}" for b in rel if b.get("pixels"))
    lines.append(f"AUSE {held['ause_px']:.2f} px, AURG {held['aurg_px']:.2f} px. By bins of the calibrated risk, the mean "
                 f"stated risk -> the mean error of its pixels (px): {pairs}.")
    return "\n".join(lines)


def model_card_interval(card: dict) -> str:
    iv = card["interval"]
    fit, held = iv["fit"], iv["held_out"]
    raw, lo, hi = fit["raw"], *fit["interval_scale"]
    a = held["all"]
    bands = a.get("bands", {})
    text = (f"**Its {100 * iv['level']:g} % interval** (outputs `lower`/`upper`, `{_file(card)}` `interval`): the raw density's "
            f"quantiles covered {raw['coverage']:.1f} % of the calibration scenes' ground truth ({raw['below']:.1f} % below, "
            f"{raw['above']:.1f} % above), so the split-conformal fit scales the lower tail x{lo:.2f} and the upper one "
            f"x{hi:.2f}. On this card's {held['scenes']} scenes the calibrated interval covers **{a['coverage']:.1f} %** of "
            f"the ground-truth pixels (All; {a['below']:.1f} % below, {a['above']:.1f} % above, mean width "
            f"{a['mean_width']:.1f} px)")
    if "noc" in held:
        text += f" and {held['noc']['coverage']:.1f} % of the non-occluded ones"
    if bands:
        text += ("; by disparity band " + " / ".join(f"{bands[b]['coverage']:.1f}" for b in bands)
                 + f" % ({' / '.join(bands)} px)")
    levels = held.get("levels") or []
    if levels:
        text += (f". At the table's levels {100 * levels[0]['level']:g}-{100 * levels[-1]['level']:g} % it holds "
                 + " / ".join(f"{lv['coverage']:.1f}" for lv in levels) + " % (All)")
    return text + "."


def _speed(card: dict) -> tuple[float, float, dict, dict]:
    """``(lowest, highest ratio to the default model, this model's ms, the default's ms)`` of the card's
    ``speed`` (``training/model_card.py --speed``), the ms keyed by ``(runtime, size)``."""
    rows = card["speed"]["rows"]
    ms = {m: {(r["runtime"], r["size"]): r["ms"] for r in rows if r["model"] == m} for m in ("this", "default")}
    ratios = [v / ms["default"][k] for k, v in ms["this"].items()]
    return min(ratios), max(ratios), ms["this"], ms["default"]


def _machine(card: dict) -> str:
    sp = card["speed"]
    return f"{sp['cores']}-core {sp['cpu_name']}"


def readme_fast_speed(card: dict) -> str:
    lo, hi, this, _ = _speed(card)
    fps = 1000.0 / this[("openvino fp32", "kitti 384x1248")]
    return (f"{lo:.2f}-{hi:.2f}x the default model's time with its risk and interval ({fps:.1f} frames/s at "
            f"384x1248 on OpenVINO, {_machine(card)})")


def infer_fast_speed(card: dict) -> str:
    lo, hi, _, _ = _speed(card)
    return f"{lo:.2f}-{hi:.2f}x the default's time"


def model_card_speed(card: dict) -> str:
    lo, hi, this, default = _speed(card)
    sp, k = card["speed"], "kitti 384x1248"
    return (f"It runs a pair in {lo:.2f}-{hi:.2f}x of the default model's time on the same runtime, its risk "
            f"and interval included (onnxruntime and OpenVINO fp32 at 384x1248 and 480x640, one run; "
            f"{_machine(card)}, {sp['cpu']}: at 384x1248 {this[('openvino fp32', k)]:,.0f} against "
            f"{default[('openvino fp32', k)]:,.0f} ms on OpenVINO fp32, {this[('onnxruntime', k)]:,.0f} against "
            f"{default[('onnxruntime', k)]:,.0f} ms on onnxruntime; `{sp['command']}`, [benchmark](benchmark.md))")


MODEL_CARD = {"model-card-synthetic": model_card_synthetic, "model-card-photopairs": model_card_photopairs,
              "model-card-real": model_card_real, "model-card-risk": model_card_risk,
              "model-card-interval": model_card_interval}  # a model's page: the same regions for every card

# card name (stereorisk/models/<name>.json) -> {page: {region: maker}}
PAGES: dict[str, dict[str, dict]] = {
    "default": {"README.md": {"readme-accuracy": readme_accuracy},
                "docs/library.md": {"library-threshold": library_threshold},
                "docs/infer.md": {"infer-levels": infer_levels},
                "docs/evaluation.md": {"evaluation-levels": evaluation_levels},
                "docs/model-card.md": MODEL_CARD},
    # issue 56: the same regions from fast.json, and its speed against the default model
    "fast": {"README.md": {"readme-fast-speed": readme_fast_speed}, "docs/infer.md": {"infer-fast-speed": infer_fast_speed},
             "docs/model-card-fast.md": {**MODEL_CARD, "model-card-speed": model_card_speed}},
}


def shipped_pages(models: Path = MODELS) -> list[tuple[str, dict, dict]]:
    """``(page, makers, card)`` for every page of every shipped card; a ``SystemExit`` naming a page
    that quotes a card ``models`` lacks."""
    out = []
    for name, pages in PAGES.items():
        path = models / f"{name}.json"
        if not path.is_file():
            quoting = [rel for rel in pages if (ROOT / rel).is_file() and REGION.search((ROOT / rel).read_text())]
            if quoting:
                raise SystemExit(f"{', '.join(quoting)} quote {path.name}, which is not in {models}")
            continue
        card = json.loads(path.read_text())
        out += [(rel, makers, card) for rel, makers in pages.items()]
    return out


def foreign_regions(page: str, makers: dict) -> frozenset:
    """The regions of ``page`` that other cards own (README.md quotes both shipped models)."""
    return frozenset(name for pages in PAGES.values() for name in pages.get(page, {}) if name not in makers)


def render(text: str, makers: dict, card: dict, path: str, foreign: frozenset = frozenset()) -> tuple[str, list[str]]:
    """``text`` with each region replaced by its maker's output; the regions that changed. Regions
    in ``foreign`` (another card's, on a page both quote) are left as they are."""
    changed, seen = [], set()

    def fill(m: re.Match) -> str:
        name, body = m.group("name"), m.group("body")
        if name in foreign:
            return m.group(0)
        if name not in makers:
            raise SystemExit(f"{path}: region card:{name} has no maker in docs/card_figures.py")
        seen.add(name)
        new = makers[name](card)
        block = body.startswith("\n")  # a block region keeps its text on lines of its own
        new = f"\n{new}\n" if block else new
        if new != body:
            changed.append(name)
        return f"<!-- card:{name} -->{new}<!-- /card -->"

    out = REGION.sub(fill, text)
    missing = sorted(set(makers) - seen)
    if missing:
        raise SystemExit(f"{path}: no region card:{', card:'.join(missing)}")
    return out, changed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 when a region differs from the card")
    ap.add_argument("--models", type=Path, default=MODELS, help="the folder of the cards (stereorisk/models)")
    args = ap.parse_args(argv)
    stale = []
    for rel, makers, card in shipped_pages(args.models):
        path = ROOT / rel
        text = path.read_text()
        out, changed = render(text, makers, card, rel, foreign_regions(rel, makers))
        stale += [f"{rel}: card:{name}" for name in changed]
        if changed and not args.check:
            path.write_text(out)
    if stale:
        print(("differs from the card: " if args.check else "rewrote: ") + "; ".join(stale))
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
