"""Untrusted model files: a .pt2 that would run code when torch loads it is refused before torch
reads it (marker-file tests, each attack first shown to be real against plain ``torch.export.load``),
the ONNX scanner agrees with the ``onnx`` package, and an ONNX file's contract is checked before
onnxruntime sees it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest

from stereorisk.modelfile import ModelFileError, check_pt2, scan_onnx

from . import crafted, fixtures

EXE = Path(sys.executable).with_name("stereorisk")


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("untrusted")
    ckpt = fixtures.tiny_checkpoint(root / "tiny.pt")
    for fmt in ("--pt2", "--onnx"):
        r = subprocess.run([str(EXE), "export", fmt, "--checkpoint", str(ckpt), "--height", "64", "--width", "96",
                            "--out", str(root / "tiny")], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    rng = np.random.default_rng(0)
    fixtures.shifted_pair(root / "l.png", root / "r.png", rng, 64, 96, 3)
    return {"root": root, "pt2": root / "tiny.pt2", "onnx": root / "tiny.onnx", "left": root / "l.png", "right": root / "r.png"}


def _torch_load_runs_payload(path: Path, marker: Path) -> bool:
    """Whether plain torch.export.load (and running the module) executes the file's payload."""
    code = ("import sys, torch\n"
            "try:\n"
            "    m = torch.export.load(sys.argv[1]).module()\n"
            "    m(torch.zeros(1, 3, 64, 96), torch.zeros(1, 3, 64, 96))\n"
            "except Exception as exc:\n"
            "    print(type(exc).__name__, exc)\n")
    subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=300)
    ran = marker.exists()
    marker.unlink(missing_ok=True)
    return ran


ATTACKS = {
    "pickled weight that then loads normally": crafted.pt2_pickled_weight,
    "sample inputs only the unsafe unpickler reads": crafted.pt2_pickled_sample_inputs,
    "guards code": crafted.pt2_guards_code,
    "a member shadowed by a NUL-suffixed twin": crafted.pt2_shadowed_member,
}


@pytest.mark.parametrize("attack", list(ATTACKS))
def test_pt2_that_would_run_code_is_refused_before_loading(attack: str, files: dict, tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    evil = ATTACKS[attack](files["pt2"], tmp_path / "evil.pt2", marker)
    assert _torch_load_runs_payload(evil, marker), "the crafted file is not a real attack on torch.export.load"
    with pytest.raises(ModelFileError):
        check_pt2(evil)
    for args in (["infer", str(files["left"]), str(files["right"]), "--out", str(tmp_path / "o")],
                 ["eval", "synthetic", "--limit", "1", "--size", "64x96"]):
        r = subprocess.run([str(EXE), *args, "--model", str(evil)], capture_output=True, text=True)
        assert r.returncode == 1 and "refused before loading" in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not marker.exists()
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_pt2_calling_a_non_aten_function_is_refused(files: dict, tmp_path: Path) -> None:
    evil = crafted.pt2_foreign_target(files["pt2"], tmp_path / "foreign.pt2")
    with pytest.raises(ModelFileError, match="torch.load"):
        check_pt2(evil)


@pytest.mark.parametrize("target", ["torch.ops.aten.from_file.default", "torch.ops.aten.copy_.default",
                                    "torch.ops.aten.set_.source_Storage", "torch.ops.aten.empty.memory_format"])
def test_pt2_aten_operators_outside_the_exports_are_refused(target: str, files: dict, tmp_path: Path) -> None:
    # aten.from_file(shared=True) + aten.copy_ writes any file; the check admits only what exports call
    with pytest.raises(ModelFileError, match="no stereorisk export calls"):
        check_pt2(crafted.pt2_foreign_target(files["pt2"], tmp_path / "op.pt2", target))


def test_pt2_operator_list_covers_every_head_and_output(files: dict, tmp_path: Path) -> None:
    from stereorisk.modelfile import PT2_TARGETS

    ckpt = files["root"] / "tiny.pt"
    # the heads, solvers and kernels whose operators differ (the fixture's export is the plain risk head)
    for name, extra in (("huber", ["--head", "huber"]), ("risk", ["--solver", "exact", "--risk"]),
                        ("gaussian", ["--kernel", "gaussian", "--risk", "--head", "expectation"])):
        r = subprocess.run([str(EXE), "export", "--pt2", "--checkpoint", str(ckpt), "--height", "64", "--width", "96",
                            "--out", str(tmp_path / name), *extra], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        check_pt2(tmp_path / f"{name}.pt2")  # every operator of a fresh export is on the list
    program = crafted.pt2_program(tmp_path / "risk.pt2")
    called = {v for k, v in crafted.json_items(program) if k == "target"}
    assert called <= PT2_TARGETS and "torch.ops.aten.grid_sampler.default" in called


@pytest.mark.filterwarnings("ignore:Duplicate name")  # the crafted archive writes one name twice
def test_pt2_member_names_that_readers_resolve_differently_are_refused(files: dict, tmp_path: Path) -> None:
    import zipfile

    evil = crafted.pt2_shadowed_member(files["pt2"], tmp_path / "nul.pt2", tmp_path / "m")
    with zipfile.ZipFile(files["pt2"]) as z:
        rel = next(n for n in z.namelist() if n.endswith("sample_inputs/model.pt"))
        clean = z.read(rel)
    with zipfile.ZipFile(evil) as z:
        assert z.read(rel) == clean  # what a zipfile-based checker reads: the clean twin
    for label, edit in (("twice", lambda r, d: {"models/model.json": d} if r == "" else d),
                        ("dot-dot", lambda r, d: {"extra/../x": b"1"} if r == "" else d),
                        ("non-ASCII", lambda r, d: {"extra/\u00e9": b"1"} if r == "" else d)):
        with pytest.raises(ModelFileError, match="two members|resolve"):
            check_pt2(crafted.rewrite_pt2(files["pt2"], tmp_path / f"{label}.pt2", edit))


def test_checkpoints_that_inflate_or_declare_more_than_they_hold_are_refused(files: dict, tmp_path: Path) -> None:
    import torch

    from stereorisk.nn.checkpoint import CheckpointError, load_weights_only

    deflated = crafted.deflated_copy(files["root"] / "tiny.pt", tmp_path / "deflated.pt")
    assert deflated.stat().st_size < (files["root"] / "tiny.pt").stat().st_size  # random weights barely compress
    assert torch.load(deflated, weights_only=True)["step"] == 0  # torch itself inflates what it finds
    with pytest.raises(CheckpointError, match="compressed member"):
        load_weights_only(deflated)
    with pytest.raises(ModelFileError, match="compressed member"):
        check_pt2(crafted.deflated_copy(files["pt2"], tmp_path / "deflated.pt2"))
    bomb = crafted.legacy_storage_bomb(tmp_path / "legacy.pt")
    for spec in (str(bomb), f"gwcnet-g:{bomb}"):  # our checkpoints and the official networks' alike
        r = subprocess.run(["bash", "-c", f"ulimit -v 3000000; exec {EXE} infer {files['left']} {files['right']} "
                            f"--model {spec} --out {tmp_path / 'o'}"], capture_output=True, text=True, timeout=300)
        assert r.returncode == 1 and "declares more data than" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and "MemoryError" not in r.stderr, r.stderr


def test_torchscript_runs_only_with_trust_model(files: dict, tmp_path: Path) -> None:
    victim = tmp_path / "victim.txt"
    victim.write_text("hello")
    evil = crafted.torchscript_file_writer(tmp_path / "evil.ts", victim)
    code = "import sys, torch; torch.jit.load(sys.argv[1])(torch.zeros(1, 3, 64, 96), torch.zeros(1, 3, 64, 96))"
    subprocess.run([sys.executable, "-c", code, str(evil)], check=True, timeout=300)
    assert victim.read_text() == "AAAAA", "the crafted file is not a real attack on torch.jit.load"
    victim.write_text("hello")
    r = subprocess.run([str(EXE), "infer", str(files["left"]), str(files["right"]), "--model", str(evil),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 1 and "--trust-model" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert victim.read_text() == "hello" and not any((tmp_path / "o").glob("*"))
    ts = tmp_path / "ok.ts"  # a real export runs when the user vouches for it
    r = subprocess.run([str(EXE), "export", "--torchscript", "--checkpoint", str(files["root"] / "tiny.pt"),
                        "--height", "64", "--width", "96", "--out", str(ts.with_suffix(""))], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([str(EXE), "infer", str(files["left"]), str(files["right"]), "--model", str(ts), "--trust-model",
                        "--out", str(tmp_path / "o2"), "--format", "npy"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert np.isfinite(np.load(tmp_path / "o2" / "l_disp.npy")).all()


def test_pt2_with_extra_members_or_not_a_zip_is_refused(files: dict, tmp_path: Path) -> None:
    extra = crafted.rewrite_pt2(files["pt2"], tmp_path / "aoti.pt2",
                                lambda rel, data: {"data/aotinductor/model/model.so": b"\x7fELF"} if rel == "" else data)
    with pytest.raises(ModelFileError, match="aotinductor"):
        check_pt2(extra)
    (tmp_path / "text.pt2").write_text("not a zip")
    with pytest.raises(ModelFileError, match="not a torch.export archive"):
        check_pt2(tmp_path / "text.pt2")


def test_clean_pt2_passes_the_check_and_runs(files: dict, tmp_path: Path) -> None:
    check_pt2(files["pt2"])
    r = subprocess.run([str(EXE), "infer", str(files["left"]), str(files["right"]), "--model", str(files["pt2"]),
                        "--out", str(tmp_path / "o"), "--format", "npy"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert np.isfinite(np.load(tmp_path / "o" / "l_disp.npy")).all()


def test_onnx_scan_agrees_with_the_onnx_package(files: dict) -> None:
    proto = onnx.load(str(files["onnx"]))
    scan = scan_onnx(files["onnx"].read_bytes())
    assert scan.metadata == {p.key: p.value for p in proto.metadata_props}
    assert scan.ops == {n.op_type for n in proto.graph.node}
    assert [i[0] for i in scan.inputs] == [i.name for i in proto.graph.input]
    for (name, dtype, dims), ref in zip(scan.inputs, proto.graph.input):
        ref_dims = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in ref.type.tensor_type.shape.dim]
        assert dims == ref_dims and dtype == "float32"
    assert scan.outputs == [o.name for o in proto.graph.output]
    assert not scan.external_data


def test_onnx_scan_finds_nested_control_flow_and_external_data(files: dict, tmp_path: Path) -> None:
    meta = crafted.onnx_metadata(files["onnx"])
    scan = scan_onnx(crafted.onnx_graph(tmp_path / "if.onnx", "if", meta).read_bytes())
    assert "If" in scan.ops and "Identity" in scan.ops  # the branch bodies are scanned too
    scan = scan_onnx(crafted.onnx_graph(tmp_path / "ext.onnx", "external", meta).read_bytes())
    assert scan.external_data
    for junk in (b"", b"\xff" * 40, files["onnx"].read_bytes()[:3000]):
        with pytest.raises(ModelFileError):
            scan_onnx(junk)


@pytest.mark.parametrize("where", ["initializer", "constant"])
def test_onnx_sparse_tensors_reading_a_file_are_refused(where: str, files: dict, tmp_path: Path, monkeypatch) -> None:
    import onnxruntime

    secret = np.float32([1, 2, 3, 4.5])
    (tmp_path / "secret.bin").write_bytes(secret.tobytes())
    evil = crafted.onnx_sparse_reader(tmp_path / "sparse.onnx", crafted.onnx_metadata(files["onnx"]), "secret.bin", where)
    monkeypatch.chdir(tmp_path)  # a session built from bytes resolves external data from the working directory
    sess = onnxruntime.InferenceSession(evil.read_bytes(), providers=["CPUExecutionProvider"])
    zeros = np.zeros((1, 3, 64, 96), np.float32)
    assert sess.run(None, {"left": zeros, "right": zeros})[0][0, 0, 0] == secret.sum(), "not a real attack"
    assert scan_onnx(evil.read_bytes()).external_data
    r = subprocess.run([str(EXE), "infer", str(files["left"]), str(files["right"]), "--model", str(evil),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 1 and "external files" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not any((tmp_path / "o").glob("*"))


def test_onnx_training_graphs_are_refused_and_run_failures_are_one_line(files: dict, tmp_path: Path) -> None:
    proto = onnx.load(str(files["onnx"]))
    proto.training_info.add().initialization.CopyFrom(onnx.helper.make_graph([], "init", [], []))
    (tmp_path / "train.onnx").write_bytes(proto.SerializeToString())
    with pytest.raises(ModelFileError, match="training graphs"):
        from stereorisk.runtime import open_exported

        open_exported(tmp_path / "train.onnx")
    fails = crafted.onnx_graph(tmp_path / "fails.onnx", "runfail", crafted.onnx_metadata(files["onnx"]))
    r = subprocess.run([str(EXE), "infer", str(files["left"]), str(files["right"]), "--model", str(fails),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 1 and "failed while running" in r.stderr, r.stderr
    lines = [line for line in r.stderr.strip().splitlines() if not line.startswith("running on")]  # auto's choice
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert not any((tmp_path / "o").glob("*"))


@pytest.mark.parametrize("op", ["ConstantOfShape", "Expand"])
def test_onnx_size_bomb_is_refused_before_running(op: str, files: dict, tmp_path: Path) -> None:
    meta = crafted.onnx_metadata(files["onnx"])
    bomb = crafted.onnx_size_bomb(tmp_path / "bomb.onnx", meta, op=op)
    assert bomb.stat().st_size < 2048
    r = subprocess.run(["bash", "-c", f"ulimit -v 3000000; exec {EXE} infer {files['left']} {files['right']} "
                        f"--model {bomb} --out {tmp_path / 'o'}"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "constant shape" in r.stderr and "Traceback" not in r.stderr, r.stderr
    small = crafted.onnx_size_bomb(tmp_path / "small.onnx", meta, side=8, op=op)  # the same graph, harmless size
    scan = scan_onnx(small.read_bytes())
    from stereorisk.modelfile import check_onnx_graph

    check_onnx_graph(scan, "float32", ("disparity",))


def test_onnx_graph_building_huge_tensors_from_the_input_shape_is_stopped_at_run_time(files: dict, tmp_path: Path) -> None:
    from stereorisk.modelfile import check_onnx_graph

    bomb = crafted.onnx_shape_bomb(tmp_path / "shape_bomb.onnx", crafted.onnx_metadata(files["onnx"]))
    check_onnx_graph(scan_onnx(bomb.read_bytes()), "float32", ("disparity",))  # passes every static check
    r = subprocess.run([str(EXE), "infer", str(files["left"]), str(files["right"]), "--model", str(bomb), "--device", "cpu",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "needed more than" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    small = crafted.onnx_shape_bomb(tmp_path / "small.onnx", crafted.onnx_metadata(files["onnx"]), factor=1)
    r = subprocess.run([str(EXE), "infer", str(files["left"]), str(files["right"]), "--model", str(small), "--device", "cpu",
                        "--out", str(tmp_path / "o2"), "--format", "npy"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr  # the same graph at a harmless size runs: the cap is not the refusal


@pytest.mark.parametrize("device", ["cpu", "openvino"])
def test_onnx_graph_chaining_matmuls_is_stopped_by_its_cpu_time(device: str, files: dict, tmp_path: Path) -> None:
    import time

    from stereorisk.runtime import ModelRunError, open_exported, openvino_core, run_cpu_seconds_at_most

    if device == "openvino" and openvino_core() is None:
        pytest.skip("OpenVINO is not installed")
    meta = crafted.onnx_metadata(files["onnx"])
    bomb = crafted.onnx_time_bomb(tmp_path / "time_bomb.onnx", meta)
    assert bomb.stat().st_size < 100_000
    opened = open_exported(bomb, device=device)  # passes every static check: each tensor is 4 MB
    side = 64 if device == "cpu" else 256  # OpenVINO's smallest side for this contract
    x = np.zeros((1, 3, side, side), np.float32)
    limit = run_cpu_seconds_at_most(json.loads(meta["config"]), side, side)
    start = time.process_time()
    with pytest.raises(ModelRunError, match="CPU seconds") as err:
        opened.run(x, x)
    used = time.process_time() - start
    assert limit <= used < 1.5 * limit + 5, (limit, used)  # stopped between two MatMuls, minutes before its end
    assert "\n" not in str(err.value)
    short = open_exported(crafted.onnx_time_bomb(tmp_path / "short.onnx", meta, side=64, count=3), device=device)
    assert np.isfinite(short.run(x, x)).all()  # the same graph, a short chain: runs; the bound is not the refusal
    if device == "openvino":  # compiled at the pair's size, the shape bomb's tensor would be folded: memory-capped
        sb = open_exported(crafted.onnx_shape_bomb(tmp_path / "shape_bomb.onnx", meta), device=device)
        with pytest.raises(ModelRunError, match="needed more than"):
            sb.run(x, x)


def test_onnx_work_a_runtime_does_while_loading_is_refused(files: dict, tmp_path: Path) -> None:
    """A chain of constant MatMuls is computed by a runtime's constant folding while it loads the
    model (OpenVINO, TensorRT; onnxruntime's is off): refused before any session; so are constants
    too large to hold."""
    from onnx import TensorProto, helper

    from stereorisk.modelfile import check_onnx_graph
    from stereorisk.runtime import open_exported

    meta = crafted.onnx_metadata(files["onnx"])
    folded = crafted.onnx_time_bomb(tmp_path / "folded.onnx", meta, folded=True)
    with pytest.raises(ModelFileError, match="computes from constants alone"):
        open_exported(folded)
    check_onnx_graph(scan_onnx(files["onnx"].read_bytes()), "float32", ("disparity",))  # a static export passes
    proto = onnx.load(str(files["onnx"]))  # a sparse initializer that densifies to 4e12 floats
    values = helper.make_tensor("huge", TensorProto.FLOAT, [1], [1.0])
    indices = helper.make_tensor("huge_idx", TensorProto.INT64, [1, 2], [0, 0])
    proto.graph.sparse_initializer.append(helper.make_sparse_tensor(values, indices, [2_000_000, 2_000_000]))
    (tmp_path / "sparse.onnx").write_bytes(proto.SerializeToString())
    with pytest.raises(ModelFileError, match="constants come to more than"):
        open_exported(tmp_path / "sparse.onnx")


def test_onnx_operators_outside_the_exports_are_refused(files: dict, tmp_path: Path) -> None:
    from stereorisk.modelfile import ONNX_OPS, check_onnx_graph

    proto = onnx.load(str(files["onnx"]))
    assert {n.op_type for n in proto.graph.node} <= ONNX_OPS
    for op_type, domain in (("Einsum", ""), ("MyOp", "com.example")):
        edited = onnx.load(str(files["onnx"]))
        edited.graph.node[0].op_type, edited.graph.node[0].domain = op_type, domain
        with pytest.raises(ModelFileError, match="no stereorisk export does"):
            check_onnx_graph(scan_onnx(edited.SerializeToString()), "float32", ("disparity",))


def test_onnx_contract_is_checked_before_onnxruntime_builds_a_session(files: dict, tmp_path: Path, monkeypatch) -> None:
    import onnxruntime

    from stereorisk.runtime import ContractError, open_exported

    bad = crafted.onnx_with_metadata(files["onnx"], tmp_path / "bad.onnx", iters="1000000000")
    built = []
    real = onnxruntime.InferenceSession
    monkeypatch.setattr(onnxruntime, "InferenceSession", lambda *a, **k: built.append(1) or real(*a, **k))
    with pytest.raises(ContractError, match="'iters'"):
        open_exported(bad)
    assert not built
    assert open_exported(files["onnx"]).contract.iters == 11 and built
