"""Export a tiny random-weight model to ONNX (both exporters, static and dynamic), TorchScript and
torch.export, and check the contract: no Loop/If/Scan, symbolic dims, parity gate, metadata."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper
from typer.testing import CliRunner

from stereorisk import build_model
from stereorisk.nn.checkpoint import save_checkpoint
from stereorisk.cli.app import app
from stereorisk.errors import StereoRiskError
from stereorisk.export import FORBIDDEN_OPS, forbidden_nodes, read_metadata
from stereorisk.export.metadata import float64_tensors
from stereorisk.runtime.predict import Predictor

from .tolerances import assert_gate

ITERS = 11


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    """A tiny model trained for 20 steps. Untrained weights can spread the refined stage's window
    over most of the range (hypotheses 20 px apart with sigma 1.1 px): the L1 median is then
    ill-conditioned and float-level differences between runtimes move it by tenths of a pixel, which
    is the model's conditioning, not the export (the expectation head agrees to 0.007 px there)."""
    from stereorisk.train.loop import get_recipe, train

    recipe = get_recipe("synthetic", preset="tiny", steps=20, crop=(64, 128), batch_size=2, workers=0,
                        synthetic_max_disp=32.0, val_samples=1, val_every=100, ckpt_every=100, lr=2e-3,
                        final_lr=2e-7, seed=1)
    path = train(recipe, tmp_path_factory.mktemp("ckpt"))
    ckpt = torch.load(path, weights_only=True)
    ckpt["step"], ckpt["recipe"]["preset"] = 7, "tiny"  # distinctive values for the metadata test
    save_checkpoint(path, {k: v for k, v in ckpt.items() if k not in ("format", "format_version")})
    return path


def _export(ckpt: Path, out: Path, *extra: str, strict: bool = True) -> str:
    r = CliRunner().invoke(app, ["export", "--checkpoint", str(ckpt), "--out", str(out), "--height", "64",
                                 "--width", "128", "--iters", str(ITERS), *(["--strict"] if strict else []), *extra])
    assert r.exit_code == 0, (r.output, r.exception)
    return r.output


# the dynamo exporter on the harder case only (symbolic sizes, checked at two sizes): each dynamo
# export costs ~50 s on a 2-core CPU, and the static case is the legacy exporter's
@pytest.mark.parametrize(("exporter", "dynamic"), [("legacy", False), ("legacy", True), ("dynamo", True)])
def test_onnx_export_is_static_unrolled_and_verified(ckpt: Path, tmp_path: Path, exporter: str, dynamic: bool) -> None:
    out = _export(ckpt, tmp_path / "m", "--onnx", "--exporter", exporter, *(["--dynamic"] if dynamic else []))
    assert "yes" in out and "NO" not in out  # the rich verification table, gate passed
    proto = onnx.load(str(tmp_path / "m.onnx"))
    ops = [n.op_type for n in proto.graph.node]
    assert not set(ops) & set(FORBIDDEN_OPS)
    # two bisection heads x ITERS steps x (hi, lo) updates: the loop really is unrolled
    assert ops.count("Where") >= 4 * ITERS
    dims = [[d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in proto.graph.input]
    if dynamic:
        assert all(isinstance(d[0], str) and isinstance(d[2], str) and isinstance(d[3], str) for d in dims), dims
        assert out.count("yes") == 2  # checked at a second size and batch 2 as well
    else:
        assert dims == [[1, 3, 64, 128], [1, 3, 64, 128]]


def test_torchscript_and_pt2_round_trip(ckpt: Path, tmp_path: Path) -> None:
    out = _export(ckpt, tmp_path / "m", "--torchscript", "--pt2", "--dynamic")
    assert "m.ts" in out and "m.pt2" in out and "NO" not in out
    ts = torch.jit.load(str(tmp_path / "m.ts"))
    left, right = (torch.rand(1, 3, 96, 160) * 255 for _ in range(2))
    ref = build_model("tiny", iters=ITERS)
    ref.load_state_dict(torch.load(ckpt, weights_only=True)["model"])
    ref.eval()
    with torch.no_grad():
        expected = ref(left, right)
        got = ts(left, right)
    diff = (got - expected).abs()
    assert float((diff > 1).float().mean()) == 0.0 and float(diff.flatten().quantile(0.999)) <= 0.05


def test_metadata_round_trips(ckpt: Path, tmp_path: Path) -> None:
    _export(ckpt, tmp_path / "m", "--onnx", "--torchscript", "--pt2", "--input-dtype", "uint8")
    cfg = torch.load(ckpt, weights_only=True)["config"]
    for suffix in ("onnx", "ts", "pt2"):
        meta = read_metadata(tmp_path / f"m.{suffix}", trusted=True)
        assert meta["format"] == "stereorisk-model" and meta["iters"] == str(ITERS)
        assert json.loads(meta["config"]) == {**cfg, "iters": ITERS} and meta["pad_multiple"] == "32"
        assert (meta["preset"], meta["recipe"], meta["step"], meta["input_dtype"]) == ("tiny", "synthetic", "7", "uint8")
        assert meta["height"] == "64" and meta["width"] == "128"


def test_exported_models_predict_like_the_checkpoint(ckpt: Path, tmp_path: Path) -> None:
    _export(ckpt, tmp_path / "m", "--onnx", "--torchscript", "--dynamic")
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 256, (50, 90, 3), dtype=np.uint8) for _ in range(2))  # padded to 64x96
    ref = Predictor.from_path(ckpt, iters=ITERS)(left, right)
    for suffix in ("onnx", "ts"):
        got = Predictor.from_path(tmp_path / f"m.{suffix}", trust_model=True)(left, right)
        assert got.shape == (50, 90)
        assert_gate(got, ref, f"{suffix} vs eager")


def test_static_export_refuses_other_sizes(ckpt: Path, tmp_path: Path) -> None:
    _export(ckpt, tmp_path / "m", "--onnx")
    pred = Predictor.from_path(tmp_path / "m.onnx")
    img = np.zeros((100, 100, 3), np.uint8)
    with pytest.raises(ValueError, match="exported for 64x128 inputs only"):
        pred(img, img)


def test_float64_check_finds_doubles() -> None:
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])
    nodes = [helper.make_node("Cast", ["x"], ["x64"], to=TensorProto.DOUBLE, name="up"),
             helper.make_node("Cast", ["x64"], ["y"], to=TensorProto.FLOAT, name="down")]
    proto = helper.make_model(helper.make_graph(nodes, "g", [x], [y]))
    found = float64_tensors(proto)
    assert "Cast up" in found and "tensor x64" in found and "Cast down" not in found
    plain = helper.make_model(helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g", [x], [y]))
    assert float64_tensors(plain) == []


def test_forbidden_node_check_sees_subgraphs() -> None:
    then = helper.make_graph([helper.make_node("Loop", [], [])], "then", [], [])
    node = helper.make_node("If", ["c"], ["y"], then_branch=then, else_branch=helper.make_graph([], "e", [], []))
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("c", TensorProto.BOOL, [])], [])
    assert sorted(forbidden_nodes(graph)) == ["If", "Loop"]


def test_bad_inputs_are_one_line_errors(ckpt: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 100)
    r = CliRunner().invoke(app, ["export", "--onnx", "--checkpoint", str(bad), "--out", str(tmp_path / "x")])
    assert isinstance(r.exception, StereoRiskError) and "not a loadable stereorisk checkpoint" in str(r.exception)
    r = CliRunner().invoke(app, ["export", "--checkpoint", str(ckpt)])
    assert isinstance(r.exception, StereoRiskError) and "at least one format" in str(r.exception)
    r = CliRunner().invoke(app, ["export", "--onnx", "--checkpoint", str(ckpt), "--height", "100"])
    assert isinstance(r.exception, StereoRiskError) and "multiples of 32" in str(r.exception)
    torch.save({"weights": 1}, tmp_path / "other.pt")
    exe = Path(sys.executable).with_name("stereorisk")
    p = subprocess.run([str(exe), "export", "--onnx", "--checkpoint", str(tmp_path / "other.pt")], capture_output=True, text=True)
    assert p.returncode == 1 and "not a stereorisk checkpoint" in p.stderr and "Traceback" not in p.stderr
    (tmp_path / "fake.onnx").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a readable exported model"):
        Predictor.from_path(tmp_path / "fake.onnx")


def test_fp16_export_runs_on_cpu_with_sampling_and_softmax_in_fp32(ckpt: Path, tmp_path: Path) -> None:
    # Not --strict: a 20-step tiny model on noise images is ill-conditioned enough that fp16 moves a
    # few % of pixels by > 1 px; the report must say so, the file must still run.
    out = _export(ckpt, tmp_path / "m", "--onnx", "--fp16", "--dynamic", strict=False)
    path = tmp_path / "m-fp16.onnx"
    assert "fp16 vs fp32" in out and "bad-1" in out
    proto = onnx.shape_inference.infer_shapes(onnx.load(str(path)))
    g = proto.graph
    types = {v.name: v.type.tensor_type.elem_type for v in list(g.value_info) + list(g.input) + list(g.output)}
    first_in = {n.op_type: [] for n in g.node}
    for n in g.node:
        if n.input:
            first_in[n.op_type].append(types.get(n.input[0]))
    # Convolutions really run in fp16; sampling and softmax in fp32 (independently of fp16_violations).
    assert set(first_in["Conv"]) == {TensorProto.FLOAT16}
    assert first_in["GridSample"] and set(first_in["GridSample"]) == {TensorProto.FLOAT}
    assert first_in["Softmax"] and set(first_in["Softmax"]) == {TensorProto.FLOAT}
    # Inputs and output keep the fp32 contract; onnxruntime's CPU provider runs it.
    assert [i.type.tensor_type.elem_type for i in g.input] == [TensorProto.FLOAT] * 2
    assert g.output[0].type.tensor_type.elem_type == TensorProto.FLOAT
    assert read_metadata(path)["precision"] == "fp16"
    left = np.random.default_rng(0).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    right = np.roll(left, -6, axis=1)  # 6 px of disparity
    ref = Predictor.from_path(ckpt)(left, right)
    got = Predictor.from_path(path)(left, right)
    assert got.dtype == np.float32 and got.shape == ref.shape and np.isfinite(got).all()
    assert np.median(np.abs(got - ref)) < 1.0  # the same model at lower precision (this one is ill-conditioned)


def test_fp16_only_for_onnx(ckpt: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["export", "--checkpoint", str(ckpt), "--torchscript", "--fp16", "--out", str(tmp_path / "m")])
    assert r.exit_code != 0 and isinstance(r.exception, StereoRiskError) and "ONNX only" in str(r.exception)


def test_weights_only_checkpoint_predicts_like_the_full_one(ckpt: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["export", "--weights", "--checkpoint", str(ckpt), "--out", str(tmp_path / "slim")])
    assert r.exit_code == 0, r.output
    slim = torch.load(tmp_path / "slim.pt", weights_only=True)
    full = torch.load(ckpt, weights_only=True)
    assert "optimizer" in full and not {"optimizer", "scheduler", "rng"} & set(slim)
    assert (tmp_path / "slim.pt").stat().st_size < ckpt.stat().st_size
    left = np.random.default_rng(1).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    right = np.roll(left, -5, axis=1)
    np.testing.assert_array_equal(Predictor.from_path(tmp_path / "slim.pt")(left, right),
                                  Predictor.from_path(ckpt)(left, right))


def test_exact_solver_exports_without_loops_and_matches_eager(ckpt: Path, tmp_path: Path) -> None:
    out = _export(ckpt, tmp_path / "m", "--onnx", "--dynamic", "--solver", "exact")
    assert "yes" in out and "NO" not in out
    proto = onnx.load(str(tmp_path / "m.onnx"))
    ops = [n.op_type for n in proto.graph.node]
    assert not set(ops) & set(FORBIDDEN_OPS)
    assert "MatMul" in ops and "GatherElements" in ops  # closed form: block sums + gathers
    # no float64 anywhere (TensorRT has none): initializers, casts, and every inferred tensor type
    inferred = onnx.shape_inference.infer_shapes(proto).graph
    assert all(t.data_type != TensorProto.DOUBLE for t in inferred.initializer)
    assert all(v.type.tensor_type.elem_type != TensorProto.DOUBLE
               for v in list(inferred.value_info) + list(inferred.output))
    assert not [n for n in inferred.node if n.op_type == "Cast"
                and any(a.name == "to" and a.i == TensorProto.DOUBLE for a in n.attribute)]
    assert read_metadata(tmp_path / "m.onnx")["solver"] == "exact"
    left = np.random.default_rng(2).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    right = np.roll(left, -5, axis=1)
    exact = Predictor.from_path(tmp_path / "m.onnx")(left, right)
    bisect30 = Predictor.from_path(ckpt, iters=30)(left, right)
    assert_gate(exact, bisect30, "onnx exact solver vs eager bisection (30 steps)")


def test_risk_output_exports_verifies_and_reaches_infer(ckpt: Path, tmp_path: Path) -> None:
    """--risk adds a second output: named and dynamic in the graph, listed in the metadata, gated
    like the disparity, leaves the disparity unchanged, and infer --format risk writes it."""
    import cv2

    out = _export(ckpt, tmp_path / "m", "--onnx", "--torchscript", "--pt2", "--dynamic", "--risk")
    assert out.count("risk") >= 3 and "NO" not in out  # a verified row per size for the risk output
    proto = onnx.load(str(tmp_path / "m.onnx"))
    assert [o.name for o in proto.graph.output] == ["disparity", "risk"]
    assert all(d.dim_param for d in proto.graph.output[1].type.tensor_type.shape.dim)
    assert read_metadata(tmp_path / "m.onnx")["outputs"] == read_metadata(tmp_path / "m.ts", trusted=True)["outputs"] == "disparity,risk"
    rng = np.random.default_rng(3)
    left, right = (rng.integers(0, 256, (50, 90, 3), dtype=np.uint8) for _ in range(2))
    plain = Predictor.from_path(ckpt, iters=ITERS)(left, right)
    ref_disp, ref_risk = Predictor.from_path(ckpt, iters=ITERS, risk=True).predict(left, right)
    assert np.array_equal(ref_disp, plain)  # asking for the risk does not change the disparity
    assert ref_risk.shape == (50, 90) and (ref_risk >= 1.1 - 1e-4).all()  # >= sigma: the kernel's own spread
    assert read_metadata(tmp_path / "m.pt2")["outputs"] == "disparity,risk"
    for suffix in ("onnx", "ts", "pt2"):
        if suffix == "pt2":  # static (64x128): feed it a pair of its own size
            left, right = (rng.integers(0, 256, (64, 128, 3), dtype=np.uint8) for _ in range(2))
            ref_disp, ref_risk = Predictor.from_path(ckpt, iters=ITERS, risk=True).predict(left, right)
        disp, risk = Predictor.from_path(tmp_path / f"m.{suffix}", risk=True, trust_model=True).predict(left, right)
        assert_gate(risk, ref_risk, f"{suffix} risk vs eager")
        assert_gate(disp, ref_disp, f"{suffix} disparity vs eager")
    # infer --format risk through onnxruntime, decoded by OpenCV, against the checkpoint in PyTorch
    left, right = (rng.integers(0, 256, (50, 90, 3), dtype=np.uint8) for _ in range(2))
    ref_risk = Predictor.from_path(ckpt, iters=ITERS, risk=True).predict(left, right)[1]
    lp, rp = tmp_path / "l.png", tmp_path / "r.png"
    for p, img in ((lp, left), (rp, right)):
        cv2.imwrite(str(p), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    r = CliRunner().invoke(app, ["infer", str(lp), str(rp), "--model", str(tmp_path / "m.onnx"), "--format", "risk,pfm",
                                 "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, (r.output, r.exception)
    decoded = cv2.imread(str(tmp_path / "o" / "l_risk.pfm"), cv2.IMREAD_UNCHANGED)
    assert decoded.shape == (50, 90)
    assert_gate(decoded, ref_risk, "infer --format risk (onnxruntime) vs eager")
    # a model exported without the output: one line saying how to get it, nothing written
    _export(ckpt, tmp_path / "plain", "--onnx", "--dynamic")
    r = CliRunner().invoke(app, ["infer", str(lp), str(rp), "--model", str(tmp_path / "plain.onnx"), "--format", "risk",
                                 "--out", str(tmp_path / "o2")])
    assert isinstance(r.exception, StereoRiskError) and "no risk output" in str(r.exception) and "--risk" in str(r.exception)
    assert not any((tmp_path / "o2").glob("*"))


def test_an_export_never_replaces_a_file_created_during_it(tmp_path: Path) -> None:
    from stereorisk.export import export_onnx, model_metadata

    model = build_model("tiny").eval()
    model.configure_head(iters=ITERS)
    target = tmp_path / "m.onnx"
    target.write_bytes(b"someone else's file")  # created while the export ran (no --force)
    with pytest.raises(FileExistsError):
        export_onnx(model, target, height=64, width=96, dynamic=False, opset=17, exporter="legacy", input_dtype="float32",
                    metadata=model_metadata(model, input_dtype="float32", dynamic=False, size=(64, 96)), exclusive=True)
    assert target.read_bytes() == b"someone else's file" and not list(tmp_path.glob(".*tmp*"))


def test_range_opening_exports_as_pooling_and_matches_eager(ckpt: Path, tmp_path: Path) -> None:
    """``export --range-opening 3``: the opening of the coarse map becomes max pools, the export passes
    --strict's gate, its config and its --weights file record the setting, and it predicts as that
    checkpoint; a checkpoint whose config already holds it exports the same graph."""
    _export(ckpt, tmp_path / "o", "--onnx", "--weights", "--range-opening", "3")
    _export(ckpt, tmp_path / "p", "--onnx")
    pools = [sum(n.op_type == "MaxPool" for n in onnx.load(str(tmp_path / f"{m}.onnx")).graph.node) for m in ("o", "p")]
    assert pools[0] == pools[1] + 8  # 4 separable min/max pools (2 each) more: erode + dilate, dilate + erode
    assert json.loads(read_metadata(tmp_path / "o.onnx")["config"])["range_opening"] == 3
    assert torch.load(tmp_path / "o.pt", weights_only=True)["config"]["range_opening"] == 3
    left = np.random.default_rng(5).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    right = np.roll(left, -4, axis=1)
    assert_gate(Predictor.from_path(tmp_path / "o.onnx")(left, right), Predictor.from_path(tmp_path / "o.pt", iters=ITERS)(left, right),
                "onnx with range_opening 3 vs its checkpoint")
    r = CliRunner().invoke(app, ["export", "--onnx", "--checkpoint", str(ckpt), "--out", str(tmp_path / "e"), "--range-opening", "4"])
    assert isinstance(r.exception, StereoRiskError) and "`range_opening` must be odd" in str(r.exception)
    assert not (tmp_path / "e.onnx").exists()


def test_risk_edge_is_stored_and_exported_risk_matches_eager(ckpt: Path, tmp_path: Path) -> None:
    """``export --risk --risk-edge 16``: the config of the file and of its --weights record it, the ONNX
    risk passes the gate against that checkpoint's eager risk and lies above the plain export's by at
    most 16 px (the disparity the same); without --risk the flag is refused before anything is written."""
    _export(ckpt, tmp_path / "e", "--onnx", "--weights", "--risk", "--risk-edge", "16")
    _export(ckpt, tmp_path / "p", "--onnx", "--risk")
    assert json.loads(read_metadata(tmp_path / "e.onnx")["config"])["risk_edge"] == 16.0
    assert torch.load(tmp_path / "e.pt", weights_only=True)["config"]["risk_edge"] == 16.0
    left = np.random.default_rng(6).integers(0, 256, (64, 128, 3), dtype=np.uint8)
    right = np.roll(left, -4, axis=1)
    (d_e, r_e), (d_w, r_w), (d_p, r_p) = (Predictor.from_path(tmp_path / name, risk=True, **kw).predict(left, right)
                                          for name, kw in (("e.onnx", {}), ("e.pt", {"iters": ITERS}), ("p.onnx", {})))
    assert_gate(r_e, r_w, "onnx risk with risk_edge 16 vs its checkpoint")
    assert_gate(d_e, d_p, "disparity with and without risk_edge")
    lift = r_e - r_p
    assert lift.min() >= -1e-3 and 0 < lift.max() <= 16.0 + 1e-3, (lift.min(), lift.max())
    r = CliRunner().invoke(app, ["export", "--onnx", "--checkpoint", str(ckpt), "--out", str(tmp_path / "n"), "--risk-edge", "16"])
    assert isinstance(r.exception, StereoRiskError) and "add `risk`" in str(r.exception)
    assert not (tmp_path / "n.onnx").exists()
