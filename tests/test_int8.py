"""``export --int8``: the gate's arithmetic against hand-computed cases, the quantized graph read
back with onnx (only the network's convolutions behind QDQ pairs; the first and classify
convolutions, sampling, softmax and risk head fp32), the runtime's int8 path and its refusals, and a
model that fails its gate not written."""

from __future__ import annotations


import numpy as np
import pytest

pytest.importorskip("onnxruntime.quantization")

from stereorisk.export.verify import GATE_INT8_BAD1, GATE_INT8_EPE, Check

from . import fixtures
from .test_bad_inputs import run_cli


def _check(bad1: float, gt_epe: float = float("nan"), ref: float = float("nan"), output: str = "disparity") -> Check:
    return Check("onnx@cpu-int8", 64, 128, 1.0, 0.1, 0.5, bad1, precision="int8", output=output, gt_epe=gt_epe, ref_gt_epe=ref)


def test_the_int8_gate_is_the_bf16_gate() -> None:
    assert (GATE_INT8_BAD1, GATE_INT8_EPE) == (5.0, 2.0)  # the limits
    assert _check(4.99, 1.0199, 1.0).passed  # 1.99 % more EPE, 4.99 % moved
    assert not _check(5.01, 1.0, 1.0).passed  # moved too many pixels
    assert not _check(1.0, 1.0201, 1.0).passed  # 2.01 % more EPE than fp32
    assert _check(1.0, 0.99, 1.0).passed  # better than fp32 is fine
    assert _check(3.0, output="risk").passed and not _check(6.0, output="risk").passed  # no ground truth: moved share only
    assert not _check(1.0, float("nan"), 1.0).passed  # a measured reference with no INT8 error is a failure
    assert _check(1.0, 1.0, 1.0).epe_change == pytest.approx(0.0)


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict:
    from stereorisk.export import ExportOptions, export_checkpoint

    root = tmp_path_factory.mktemp("int8")
    ckpt = fixtures.tiny_checkpoint(root / "tiny.pt")
    result = export_checkpoint(ckpt, ExportOptions(formats=("onnx",), out=root / "m", height=64, width=128, int8=True,
                                                   int8_scenes=1, risk=True))
    return {"root": root, "ckpt": ckpt, "result": result, "fp32": root / "m.onnx", "int8": root / "m.int8.onnx"}


def test_only_the_network_convolutions_are_quantized(exported) -> None:
    import onnx

    from stereorisk.export.quantize import FP32_CONVS, NETWORK_MODULES

    assert exported["int8"] in exported["result"].files and exported["result"].passed
    fp32, q = onnx.load(str(exported["fp32"])), onnx.load(str(exported["int8"]))
    meta = {p.key: p.value for p in q.metadata_props}
    assert meta["precision"] == "int8" and meta["outputs"] == "disparity,risk"
    producers = {o: n for n in q.graph.node for o in n.output}
    inits = {i.name for i in q.graph.initializer}
    convs = {n.name for n in fp32.graph.node if n.op_type == "Conv" and n.name.startswith(NETWORK_MODULES)}
    kept = {c for c in convs if FP32_CONVS.search(c)}
    assert any("classify" in c for c in kept) and any("stem.0" in c for c in kept)

    def weight_is_int8(conv) -> bool:  # the weight input comes from a DequantizeLinear of an int8 initializer
        src = producers.get(conv.input[1])
        return src is not None and src.op_type == "DequantizeLinear" and src.input[0] in inits

    qconvs = {n.name for n in q.graph.node if n.op_type == "Conv" and weight_is_int8(n)}
    assert qconvs == convs - kept  # every other network convolution, none of the first and classify ones
    # each QDQ pair sits on a quantized convolution's weight, input or output tensor
    readers: dict[str, list] = {}
    for n in q.graph.node:
        for i in n.input:
            readers.setdefault(i, []).append(n)
    for n in q.graph.node:
        if n.op_type == "QuantizeLinear":
            dqs = [r for r in readers.get(n.output[0], []) if r.op_type == "DequantizeLinear"]
            feeds_qconv = any(r.name in qconvs for d in dqs for r in readers.get(d.output[0], []))
            from_qconv = getattr(producers.get(n.input[0]), "name", None) in qconvs
            assert dqs and (feeds_qconv or from_qconv), n.name
    # no other operator is quantized: the graph holds the fp32 graph's operators in the same numbers
    # (GridSample, softmax, the risk head's arithmetic run as they do in fp32), plus only Q/DQ pairs
    count = lambda m, op: sum(n.op_type == op for n in m.graph.node)  # noqa: E731
    ops = {n.op_type for n in fp32.graph.node}
    assert {n.op_type for n in q.graph.node} - ops == {"QuantizeLinear", "DequantizeLinear"}
    assert all(count(q, op) == count(fp32, op) for op in ops if op != "Identity")  # Identity: the tool's bias copies
    for op in ("GridSample", "Softmax", "Exp", "ReduceSum", "GatherElements"):
        assert count(fp32, op) > 0 or op == "Softmax"


def test_int8_runs_where_asked_and_refuses_otherwise(exported, tmp_path, monkeypatch, capsys) -> None:
    left, right = (np.random.default_rng(s).integers(0, 256, (64, 128, 3), dtype=np.uint8) for s in (0, 1))
    for name, img in (("l.png", left), ("r.png", right)):
        fixtures.write_rgb(tmp_path / name, img)
    pair = [str(tmp_path / "l.png"), str(tmp_path / "r.png")]
    rc, text, err = run_cli(monkeypatch, capsys, "infer", *pair, "--model", str(exported["int8"]), "--precision", "int8",
                            "--format", "pfm", "--no-check", "--out", str(tmp_path / "o"))
    assert rc == 0 and "int8" in " ".join((text + err).split()), text + err
    for model, words in ((exported["fp32"], "export --onnx --int8"), (exported["ckpt"], "INT8 ONNX export")):
        rc, text, err = run_cli(monkeypatch, capsys, "infer", *pair, "--model", str(model), "--precision", "int8",
                                "--out", str(tmp_path / "x"))
        lines = [ln for ln in (text + err).splitlines() if ln.startswith("error")]
        assert rc == 1 and len(lines) == 1 and words in " ".join((text + err).split()), text + err


def test_a_model_that_fails_its_gate_is_not_written(exported, tmp_path, monkeypatch, capsys) -> None:
    import importlib

    verify = importlib.import_module("stereorisk.export.verify")  # the module (the package exports a function of that name)
    monkeypatch.setattr(verify, "GATE_INT8_BAD1", -1.0)  # nothing passes
    rc, text, err = run_cli(monkeypatch, capsys, "export", "--onnx", "--int8", "--int8-scenes", "1", "--checkpoint",
                            str(exported["ckpt"]), "--height", "64", "--width", "128", "--out", str(tmp_path / "g"))
    out = " ".join((text + err).split())
    assert rc == 1 and "failed its gate and was not written" in out, out
    assert (tmp_path / "g.onnx").is_file() and not (tmp_path / "g.int8.onnx").exists()
    assert not [p for p in tmp_path.iterdir() if "int8" in p.name]  # no temporary left either


def test_openvino_runs_the_quantized_convolutions_as_int8_kernels(exported) -> None:
    """OpenVINO's own per-node counters (docs/ov_profile.py): every convolution behind a QDQ pair runs
    an int8 kernel, every one kept fp32 (features, classify) an f32 kernel; the fp32 export has no int8."""
    pytest.importorskip("openvino")
    import importlib.util
    from pathlib import Path

    from stereorisk.export import ExportOptions, export_checkpoint

    # OpenVINO needs 256 px per side for the pyramid pooling (the runtime refuses less), so a 256x256
    # export of the same tiny weights; its gate is not what this test is about
    root = exported["root"] / "ov256"
    export_checkpoint(exported["ckpt"], ExportOptions(formats=("onnx",), out=root / "m", height=256, width=256, int8=True,
                                                      int8_scenes=1, force=True))

    spec = importlib.util.spec_from_file_location("ov_profile", Path(__file__).resolve().parents[1] / "docs" / "ov_profile.py")
    ov_profile = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ov_profile)
    from stereorisk.export.quantize import FP32_CONVS

    def conv_kernels(path) -> dict[str, str]:  # ONNX Conv node -> OpenVINO's kernel (fused nodes keep the conv's name)
        rows = ov_profile.profile(str(path), 256, 256, threads=1)
        assert {ov_profile.module_of(r[0]) for r in rows} >= {"features", "coarse/reduce", "fine/classify", "other"}
        return {r[0].split("/WithoutBiases")[0]: r[2] for r in rows if r[1] == "Convolution" and r[0].startswith(("/coarse/", "/fine/"))}

    q, f = conv_kernels(root / "m.int8.onnx"), conv_kernels(root / "m.onnx")
    assert q and set(q) == set(f)
    assert all(("I8" in k) != bool(FP32_CONVS.search(n)) for n, k in q.items()), q
    assert not any("I8" in k for k in f.values())


def test_the_profile_names_each_networks_modules_and_leaves_graph_level_nodes_to_other() -> None:
    """``docs/ov_profile.py``'s module of an OpenVINO node name: the cascade's two-level stages, the
    fast network's modules, and ``other`` for graph-level nodes and the reorders OpenVINO names
    after them (``/Div_abcd_acdb_/features/...`` follows the graph-level ``/Div``)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("ov_profile", Path(__file__).resolve().parents[1] / "docs" / "ov_profile.py")
    ov_profile = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ov_profile)
    cases = {"/coarse/reduce/reduce.0/conv/Conv": "coarse/reduce", "/features/net/net.0/Conv/WithoutBiases": "features",
             "/cost_filter/blocks.0/Conv": "cost_filter", "/aggregation/dec1/block/Conv": "aggregation",
             "/MatMul_4": "other", "/Div_abcd_acdb_/features/net/net.0/Conv/WithoutBiases": "other", "Parameter_1": "other"}
    assert {name: ov_profile.module_of(name) for name in cases} == cases
