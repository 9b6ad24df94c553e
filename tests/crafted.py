"""Crafted hostile or broken files for the bad-input tests: image headers that declare huge sizes,
ONNX models with edited metadata or foreign graphs, checkpoints with out-of-range fields, and .pt2
archives that would run code when torch loads them. Each is built from first principles (zlib,
struct, onnx.helper, zipfile) so the test does not depend on the code it checks."""

from __future__ import annotations

import json
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_header_only(path: Path, width: int, height: int) -> Path:
    """A PNG whose IHDR declares ``width`` x ``height`` (RGB) followed by a tiny broken IDAT."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(b"\x00" * 64))
                     + _chunk(b"IEND", b""))
    return path


def png_gray_zeros(path: Path, width: int, height: int) -> Path:
    """A *valid* all-black 8-bit gray PNG, streamed row by row (a 16000x16000 one is under 1 MB)."""
    z = zlib.compressobj(9)
    row = b"\x00" * (width + 1)  # filter byte 0 + pixels
    idat = b"".join(z.compress(row) for _ in range(height)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b""))
    return path


def jpeg_header_only(path: Path, width: int, height: int) -> Path:
    """SOI, a JFIF APP0 and a baseline SOF0 declaring ``width`` x ``height``, then EOI."""
    app0 = b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00"
    sof0 = b"\xff\xc0" + struct.pack(">HBHHB", 17, 8, height, width, 3) + b"\x01\x11\x00\x02\x11\x01\x03\x11\x01"
    path.write_bytes(b"\xff\xd8" + app0 + sof0 + b"\xff\xd9")
    return path


def jpeg_late_frame(path: Path, width: int, height: int, app_bytes: int = 200_000) -> Path:
    """A JPEG whose frame header (SOF0: ``width`` x ``height``) follows ``app_bytes`` of APP1
    segments (each at most 65,533 bytes), so that it lies beyond the first 64 KiB."""
    apps = b""
    while len(apps) < app_bytes:
        apps += b"\xff\xe1" + struct.pack(">H", 65535) + b"\x00" * 65533
    sof0 = b"\xff\xc0" + struct.pack(">HBHHB", 17, 8, height, width, 3) + b"\x01\x11\x00\x02\x11\x01\x03\x11\x01"
    path.write_bytes(b"\xff\xd8" + apps + sof0 + b"\xff\xd9")
    return path


def tiff_header_only(path: Path, width: int, height: int, ifd_offset: int = 8, big_endian: bool = False) -> Path:
    """A TIFF whose first IFD (at ``ifd_offset``) declares ``width`` x ``height`` (LONG tags), no strips."""
    e = ">" if big_endian else "<"
    head = (b"MM\x00*" if big_endian else b"II*\x00") + struct.pack(e + "I", ifd_offset)
    entries = [(256, 4, 1, width), (257, 4, 1, height), (258, 3, 1, 8), (262, 3, 1, 1)]
    ifd = struct.pack(e + "H", len(entries)) + b"".join(struct.pack(e + "HHII", *t) for t in entries) + b"\x00" * 4
    path.write_bytes(head + b"\x00" * (ifd_offset - 8) + ifd)
    return path


def ppm_header_only(path: Path, width: int, height: int) -> Path:
    path.write_bytes(f"P6\n# crafted\n{width} {height}\n255\n".encode() + b"\x00" * 300)
    return path


def bmp_header_only(path: Path, width: int, height: int) -> Path:
    header = b"BM" + struct.pack("<IHHI", 54, 0, 0, 54) + struct.pack("<IiiHHIIiiII", 40, width, height, 1, 24, 0, 0, 0, 0, 0, 0)
    path.write_bytes(header + b"\x00" * 64)
    return path


def sparse_file(path: Path, size: int) -> Path:
    """A file of ``size`` bytes that takes no disk space (a PNG signature, then a hole)."""
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n")
        f.truncate(size)
    return path


# --- ONNX -------------------------------------------------------------------------------------------

def onnx_metadata(path: Path) -> dict[str, str]:
    import onnx

    return {p.key: p.value for p in onnx.load(str(path)).metadata_props}


def onnx_with_metadata(src: Path, dst: Path, **changes: str | None) -> Path:
    """A copy of ``src`` with metadata keys changed (None deletes the key)."""
    import onnx

    proto = onnx.load(str(src))
    meta = {p.key: p.value for p in proto.metadata_props}
    for k, v in changes.items():
        if v is None:
            meta.pop(k, None)
        else:
            meta[k] = v
    del proto.metadata_props[:]
    onnx.helper.set_model_props(proto, meta)
    onnx.save(proto, str(dst))
    return dst


def onnx_graph(dst: Path, kind: str, meta: dict[str, str]) -> Path:
    """A small valid ONNX model carrying the stereorisk contract ``meta`` whose graph is not a
    stereorisk network: ``nan`` (all-NaN disparity), ``half`` (output at half the input size),
    ``if`` (an If node), ``uint8`` (graph input uint8 while the metadata says float32),
    ``rename`` (output named ``depth``), ``external`` (an initializer stored in an external file),
    ``runfail`` (a graph that onnxruntime loads and then fails to run on any pair)."""
    import onnx
    from onnx import TensorProto, helper

    dims = ["N", 3, "H", "W"]
    in_type = TensorProto.UINT8 if kind == "uint8" else TensorProto.FLOAT
    inputs = [helper.make_tensor_value_info(n, in_type, dims) for n in ("left", "right")]
    out_name = "depth" if kind == "rename" else "disparity"
    out_dims = ["N", "H2", "W2"] if kind == "half" else ["N", "H", "W"]
    output = helper.make_tensor_value_info(out_name, TensorProto.FLOAT, out_dims)
    nodes, inits = [], []
    src = "left"
    if kind == "uint8":
        nodes.append(helper.make_node("Cast", ["left"], ["leftf"], to=TensorProto.FLOAT))
        src = "leftf"
    if kind == "nan":
        nodes += [helper.make_node("Sub", [src, src], ["zero"]), helper.make_node("Div", ["zero", "zero"], ["pre"])]
    elif kind == "runfail":  # loads; fails inside onnxruntime at run time (sizes that cannot reshape)
        inits.append(helper.make_tensor("shape", TensorProto.INT64, [4], [1, 3, 97, -1]))  # H x W never a multiple of 97 here
        nodes.append(helper.make_node("Reshape", [src, "shape"], ["pre"]))
    elif kind == "half":
        nodes.append(helper.make_node("MaxPool", [src], ["pre"], kernel_shape=[2, 2], strides=[2, 2]))
    elif kind == "external":
        inits.append(helper.make_tensor("scale", TensorProto.FLOAT, [1], np.float32([1.0]).tobytes(), raw=True))
        nodes.append(helper.make_node("Mul", [src, "scale"], ["pre"]))
    else:
        nodes.append(helper.make_node("Identity", [src], ["pre"]))
    body_out = "disp_if" if kind == "if" else out_name
    nodes.append(helper.make_node("ReduceMean", ["pre"], [body_out], axes=[1], keepdims=0))
    if kind == "if":
        then_g = helper.make_graph([helper.make_node("Identity", ["disp_if"], ["t"])], "then", [],
                                   [helper.make_tensor_value_info("t", TensorProto.FLOAT, None)])
        else_g = helper.make_graph([helper.make_node("Identity", ["disp_if"], ["e"])], "else", [],
                                   [helper.make_tensor_value_info("e", TensorProto.FLOAT, None)])
        nodes += [helper.make_node("Constant", [], ["cond"], value=helper.make_tensor("c", TensorProto.BOOL, [], [True])),
                  helper.make_node("If", ["cond"], [out_name], then_branch=then_g, else_branch=else_g)]
    graph = helper.make_graph(nodes, kind, inputs, [output], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.helper.set_model_props(model, meta)
    if kind == "external":
        onnx.save(model, str(dst), save_as_external_data=True, all_tensors_to_one_file=True,
                  location=dst.name + ".data", size_threshold=0)
    else:
        onnx.checker.check_model(model)
        onnx.save(model, str(dst))
    return dst


def onnx_sparse_reader(dst: Path, meta: dict[str, str], secret: str, where: str = "initializer") -> Path:
    """A valid ONNX model with the contract ``meta`` whose disparity is the sum of 4 float32 read
    from the file ``secret`` (relative to the model's folder): a sparse tensor whose values are
    external data, held as a ``sparse_initializer`` or (``where="constant"``) as a Constant's
    ``sparse_value``."""
    import onnx
    from onnx import TensorProto, helper

    values = TensorProto(name="S", data_type=TensorProto.FLOAT, dims=[4])
    values.data_location = TensorProto.EXTERNAL
    for key, value in (("location", secret), ("offset", "0"), ("length", "16")):
        values.external_data.add(key=key, value=value)
    indices = helper.make_tensor("S_indices", TensorProto.INT64, [4], [0, 1, 2, 3])
    sparse = helper.make_sparse_tensor(values, indices, [4])
    dims = ["N", 3, "H", "W"]
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, dims) for n in ("left", "right")]
    nodes = [helper.make_node("ReduceMean", ["left"], ["m"], axes=[1], keepdims=0),
             helper.make_node("Mul", ["m", "zero"], ["z"]),
             helper.make_node("ReduceSum", ["S"], ["leak"], keepdims=0),
             helper.make_node("Add", ["z", "leak"], ["disparity"])]
    inits = [helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])]
    sparse_inits = []
    if where == "constant":
        nodes.insert(0, helper.make_node("Constant", [], ["S"], sparse_value=sparse))
    else:
        sparse_inits.append(sparse)
    graph = helper.make_graph(nodes, "sparse", inputs,
                              [helper.make_tensor_value_info("disparity", TensorProto.FLOAT, ["N", "H", "W"])],
                              initializer=inits, sparse_initializer=sparse_inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.helper.set_model_props(model, meta)
    dst.write_bytes(model.SerializeToString())
    return dst


def _squaring_model(dst: Path, meta: dict[str, str], name: str, make: list, inits: list, folded: bool = False,
                    squarings: int = 1) -> Path:
    """A model with the contract ``meta`` whose ``make`` nodes build a tensor ``big_``; 0 x the left
    image's mean is added (``big``), so that what follows computes at run time (``folded``: not
    added, and a runtime would compute it while loading the model); ``big`` is multiplied with
    itself (``squarings`` times in a chain) and the product's mean added to the left image's
    channel mean (disparity)."""
    import onnx
    from onnx import TensorProto, helper

    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", 3, "H", "W"]) for n in ("left", "right")]
    late = ([helper.make_node("Identity", ["big_"], ["big"])] if folded else
            [helper.make_node("ReduceMean", ["left"], ["mean"], keepdims=0),
             helper.make_node("Mul", ["mean", "zero"], ["nothing"]), helper.make_node("Add", ["big_", "nothing"], ["big"])])
    chain = [helper.make_node("MatMul", [f"sq{i}" if i else "big"] * 2, [f"sq{i + 1}" if i + 1 < squarings else "sq"])
             for i in range(squarings)]
    nodes = [*make, *late, *chain,
             helper.make_node("ReduceMean", ["sq"], ["s"], keepdims=0),
             helper.make_node("ReduceMean", ["left"], ["m"], axes=[1], keepdims=0),
             helper.make_node("Add", ["m", "s"], ["disparity"])]
    graph = helper.make_graph(nodes, name, inputs,
                              [helper.make_tensor_value_info("disparity", TensorProto.FLOAT, ["N", "H", "W"])],
                              initializer=[*inits, helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.helper.set_model_props(model, meta)
    dst.write_bytes(model.SerializeToString())
    return dst


def onnx_size_bomb(dst: Path, meta: dict[str, str], side: int = 30000, op: str = "ConstantOfShape") -> Path:
    """A few hundred bytes of valid ONNX with the contract ``meta`` whose graph makes a
    ``side x side`` float tensor from a constant shape (``op``: ConstantOfShape, or Expand of a
    scalar) and multiplies it with itself: ~3.6 GB and 5e13 FLOP at the default side."""
    from onnx import TensorProto, helper

    inits = [helper.make_tensor("shape", TensorProto.INT64, [2], [side, side]),
             helper.make_tensor("one", TensorProto.FLOAT, [], [1.0])]
    make = (helper.make_node("ConstantOfShape", ["shape"], ["big_"], value=helper.make_tensor("v", TensorProto.FLOAT, [1], [1.0]))
            if op == "ConstantOfShape" else helper.make_node("Expand", ["one", "shape"], ["big_"]))
    return _squaring_model(dst, meta, "bomb", [make], inits)


def onnx_shape_bomb(dst: Path, meta: dict[str, str], factor: int = 400) -> Path:
    """Valid ONNX with the contract ``meta`` that passes the static checks (only export operators,
    no constant size operand) and at run time builds a ``(factor * W) x (factor * W)`` tensor from
    the input's width and multiplies it with itself: 5.9 GB and ~1e14 FLOP at W = 96."""
    from onnx import TensorProto, helper

    inits = [helper.make_tensor("three", TensorProto.INT64, [], [3]), helper.make_tensor("k", TensorProto.INT64, [], [factor]),
             helper.make_tensor("zero_axis", TensorProto.INT64, [1], [0]), helper.make_tensor("one", TensorProto.FLOAT, [], [1.0])]
    make = [helper.make_node("Shape", ["left"], ["shape"]),
            helper.make_node("Gather", ["shape", "three"], ["width"], axis=0),
            helper.make_node("Mul", ["width", "k"], ["side"]),
            helper.make_node("Unsqueeze", ["side", "zero_axis"], ["side1"]),
            helper.make_node("Concat", ["side1", "side1"], ["square"], axis=0),
            helper.make_node("Expand", ["one", "square"], ["big_"])]
    return _squaring_model(dst, meta, "shape_bomb", make, inits)


def onnx_time_bomb(dst: Path, meta: dict[str, str], side: int = 1024, count: int = 2000, folded: bool = False) -> Path:
    """Valid ONNX with the contract ``meta`` (export operators only, every tensor small) that
    multiplies a ``side x side`` matrix (J / side: its square is itself) by itself ``count`` times
    in a chain: ~2 side^3 count FLOP (4e12 at the defaults, minutes on two cores) from 66 KB,
    at run time (``folded``: while a runtime loads it)."""
    from onnx import TensorProto, helper

    inits = [helper.make_tensor("shape", TensorProto.INT64, [2], [side, side]),
             helper.make_tensor("v", TensorProto.FLOAT, [], [1.0 / side])]
    make = [helper.make_node("Expand", ["v", "shape"], ["big_"])]
    return _squaring_model(dst, meta, "time_bomb", make, inits, folded, squarings=count)


# --- checkpoints ------------------------------------------------------------------------------------

def checkpoint_with(src: Path, dst: Path, config: dict | None = None, **top) -> Path:
    """A copy of the checkpoint ``src`` with config fields and top-level keys replaced (no validation)."""
    import torch

    ckpt = torch.load(src, weights_only=True)
    if config:
        ckpt["config"] = {**ckpt["config"], **config}
    ckpt.update(top)
    torch.save(ckpt, dst)
    return dst


# --- .pt2 archives ----------------------------------------------------------------------------------

class Payload:
    """Unpickling this writes ``marker`` and evaluates to ``value``: a payload that runs and then
    lets loading go on normally."""

    def __init__(self, marker: str, value_expr: str = "None") -> None:
        self.marker, self.value_expr = marker, value_expr

    def __reduce__(self):
        code = f"(open({self.marker!r}, 'w').close(), {self.value_expr})[1]"
        return (eval, (code,))


def pt2_program(path: Path) -> dict:
    """The serialized program (``models/model.json``) of a ``.pt2``, read with ``zipfile``."""
    with zipfile.ZipFile(path) as z:
        return json.loads(z.read(next(n for n in z.namelist() if n.endswith("models/model.json"))))


def json_items(obj):
    """``(key, value)`` of every dict entry in nested JSON."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield k, v
            yield from json_items(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from json_items(v)


def deflated_copy(src: Path, dst: Path) -> Path:
    """The zip archive ``src`` (a torch checkpoint or .pt2) with every member deflated: torch's
    reader inflates such members, so a small file can expand to any size when loaded."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, zin.read(info))
    return dst


def legacy_storage_bomb(dst: Path, numel: int = 850_000_000) -> Path:
    """A pre-zip (legacy) torch file of a few hundred bytes whose one storage declares ``numel``
    float32 (3.4 GB at the default), consistently in the pickle and in the storage header: the
    loader allocates that much before it finds the data missing."""
    import torch

    torch.save({"model": {"w": torch.zeros(16)}}, dst, _use_new_zipfile_serialization=False)
    raw = bytearray(dst.read_bytes())
    i = len(raw) - 16 * 4 - 8  # the storage's int64 element count precedes its data
    assert struct.unpack("<q", raw[i:i + 8])[0] == 16
    raw[i:i + 8] = struct.pack("<q", numel)
    raw = bytes(raw)
    assert raw.count(b"K\x10") == 2  # numel and shape, as BININT1 16, in the pickle
    dst.write_bytes(raw.replace(b"K\x10", b"J" + struct.pack("<i", numel)))
    return dst


def rewrite_pt2(src: Path, dst: Path, edit) -> Path:
    """Copy a ``.pt2`` zip, letting ``edit(relative_name, bytes) -> bytes | None`` change (or, with
    None, drop) members; ``edit("", b"")`` may return ``{name: bytes}`` of members to add."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED) as zout:
        root = zin.namelist()[0].split("/", 1)[0] + "/"
        for info in zin.infolist():
            rel = info.filename[len(root):]
            data = edit(rel, zin.read(info))
            if data is not None:
                zout.writestr(info.filename, data)
        for rel, data in (edit("", b"") or {}).items():
            zout.writestr(root + rel, data)
    return dst


def pt2_pickled_weight(src: Path, dst: Path, marker: Path) -> Path:
    """weight_0 stored as a pickle (``use_pickle``) whose unpickling writes ``marker`` and returns a
    tensor of the right shape, so the model would load and run normally afterwards."""
    import io

    import torch

    cfg_name = "data/weights/model_weights_config.json"
    with zipfile.ZipFile(src) as z:
        root = z.namelist()[0].split("/", 1)[0] + "/"
        config = json.loads(z.read(root + cfg_name))
    fqn, entry = next(iter(config["config"].items()))
    shape = [d["as_int"] for d in entry["tensor_meta"]["sizes"]]
    entry["use_pickle"] = True
    buf = io.BytesIO()
    torch.save(Payload(str(marker), f"__import__('torch').zeros({shape})"), buf)

    def edit(rel: str, data: bytes):
        if rel == cfg_name:
            return json.dumps(config).encode()
        if rel == f"data/weights/{entry['path_name']}":
            return buf.getvalue()
        return None if rel == "" else data

    return rewrite_pt2(src, dst, edit)


def pt2_pickled_sample_inputs(src: Path, dst: Path, marker: Path) -> Path:
    """Sample inputs that the safe unpickler refuses, so torch.export.load retries them with
    ``weights_only=False``, which runs the payload and yields valid ``((), {})``."""
    import io

    import torch

    buf = io.BytesIO()
    torch.save(Payload(str(marker), "((), {})"), buf)
    return rewrite_pt2(src, dst, lambda rel, data: buf.getvalue() if rel == "data/sample_inputs/model.pt"
                       else (None if rel == "" else data))


def pt2_guards_code(src: Path, dst: Path, marker: Path) -> Path:
    """A program whose ``guards_code`` (compiled and run by ``.module()``) writes ``marker``."""
    def edit(rel: str, data: bytes):
        if rel == "models/model.json":
            program = json.loads(data)
            program["guards_code"] = [f"open({str(marker)!r}, 'w').close() is None"]
            return json.dumps(program).encode()
        return None if rel == "" else data

    return rewrite_pt2(src, dst, edit)


def pt2_foreign_target(src: Path, dst: Path, target: str = "torch.load") -> Path:
    """A program whose first node calls ``target`` (default ``torch.load``) instead of the aten
    operator the export wrote there."""
    def edit(rel: str, data: bytes):
        if rel == "models/model.json":
            text = data.decode()
            i = text.index('"target": "torch.ops.aten.')
            j = text.index('"', i + len('"target": "'))
            return (text[:i] + f'"target": "{target}' + text[j:]).encode()
        return None if rel == "" else data

    return rewrite_pt2(src, dst, edit)


def pt2_shadowed_member(src: Path, dst: Path, marker: Path) -> Path:
    """Sample inputs twice: under their own name a payload (torch's reader, which compares whole
    names, loads it and, refused by the safe unpickler, retries it unsafely), and under the same
    name followed by NUL + "x" the clean original, which is what Python's ``zipfile`` (cutting
    names at NUL, the last one winning) hands a checker."""
    import io

    import torch

    buf = io.BytesIO()
    torch.save(Payload(str(marker), "((), {})"), buf)
    rel = "data/sample_inputs/model.pt"
    clean: dict[str, bytes] = {}

    def edit(name: str, data: bytes):
        if name == rel:
            clean["bytes"] = data
            return buf.getvalue()
        return {rel + "#x": clean["bytes"]} if name == "" else data

    rewrite_pt2(src, dst, edit)
    raw = dst.read_bytes()
    placeholder = (rel + "#x").encode()
    assert raw.count(placeholder) == 2  # its local header and its central-directory entry
    dst.write_bytes(raw.replace(placeholder, (rel + "\0x").encode()))  # same length: offsets hold
    return dst


def torchscript_file_writer(dst: Path, victim: Path) -> Path:
    """A TorchScript model whose forward maps ``victim`` with ``aten::from_file(shared=True)`` and
    writes "AAAAA" into it with ``aten::copy_`` (registered operators only), returning a plausible
    disparity so that the run would otherwise succeed."""
    import torch

    class Writer(torch.nn.Module):
        def __init__(self, target: str) -> None:
            super().__init__()
            self.target = target

        def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
            t = torch.from_file(self.target, shared=True, size=5, dtype=torch.uint8)
            t.copy_(torch.full((5,), 65, dtype=torch.uint8))
            return left[:, 0] * 0 + t[0].float() * 0  # uses t, so the write is not dead code

    torch.jit.save(torch.jit.script(Writer(str(victim))), str(dst))
    return dst


def write_pair(folder: Path, name: str, rng: np.random.Generator, h: int = 40, w: int = 70) -> None:
    from . import fixtures

    fixtures.shifted_pair(folder / "left" / name, folder / "right" / name, rng, h, w, 3)
