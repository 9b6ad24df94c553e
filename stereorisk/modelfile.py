"""Untrusted model files, read before anything runs: the ONNX graph scan and the ``.pt2`` archive check.

A model file handed to ``infer``/``eval``/``submit`` is untrusted input. Nothing in it may run code
and nothing may be fed to a runtime before it has been checked:

- **ONNX**: the protobuf is read here with a small wire-format reader (the ``onnx`` package is not
  part of the runtime install, and only a handful of fields are needed): the ``metadata_props``
  contract, every node's operator (also inside sub-graphs and model-local functions), the graph's
  inputs and outputs, and whether any tensor points at external data (a file path chosen by the
  file's author). The session is then built from the very bytes that were checked, so the file
  cannot change between check and load.
- **.pt2** (``torch.export``): ``torch.export.load`` unpickles weights marked ``use_pickle`` and
  sample inputs with ``weights_only=False`` as a fallback, evaluates symbolic-shape strings with
  ``sympy.sympify`` (Python ``eval``), compiles and executes the program's ``guards_code`` and may load
  AOTInductor shared libraries. :func:`check_pt2` refuses every one of those before the archive is
  opened by torch: only the members a static stereorisk export writes, raw (non-pickled) tensors,
  sample inputs that load with ``weights_only=True``, no guards, no symbolic expressions, member
  names every zip reader resolves alike (:func:`canonical_members`) and only the operators a
  stereorisk export calls (:data:`PT2_TARGETS`).
- **TorchScript** (``.ts``): ``torch.jit.load`` compiles the archive's code and runs its
  ``__setstate__`` methods while loading, and a TorchScript graph may call any registered operator
  (``aten::from_file(shared=True)`` + ``aten::copy_`` writes any file). That cannot be ruled out
  before loading, so a ``.ts`` file is opened only when the caller says it is trusted
  (:func:`check_torchscript`; ``--trust-model`` on the command line).
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from stereorisk.errors import StereoRiskError

MAX_MODEL_BYTES = 2 << 30  # protobuf's own 2 GiB limit; a larger "model" is not one we wrote
FORBIDDEN_OPS = ("Loop", "If", "Scan", "SequenceMap")  # exports unroll the bisection: no control flow
# Every operator (default domain) in a stereorisk ONNX export, and nothing else: the union over the
# architectures, heads, solvers (bisect, exact), kernels, outputs, input dtypes, fp16, int8, both exporters
# and opsets 16-20 that 'stereorisk export --onnx' writes (tests/test_untrusted.py re-derives it from fresh exports).
ONNX_OPS = frozenset((
    "Abs", "Add", "And", "AveragePool", "BatchNormalization", "Cast", "Clip", "Concat", "Constant",
    "ConstantOfShape", "Conv", "ConvTranspose", "Div", "Equal", "Erf", "Exp", "Expand", "Floor", "Gather",
    "GatherElements", "Greater", "GreaterOrEqual", "GridSample", "Identity", "Less", "LessOrEqual", "Log",
    "MatMul", "Max", "MaxPool", "Min", "Mod", "Mul", "Neg", "Not", "Or", "Pad", "Range", "Reciprocal",
    "QuantizeLinear", "DequantizeLinear",  # INT8 exports (--int8): the QDQ pairs around the network's convolutions
    "ReduceMax", "ReduceMean", "ReduceMin", "ReduceSum", "Relu", "Reshape", "Resize", "Shape", "Sigmoid",
    "Slice", "Softmax", "Split", "Sqrt", "Squeeze", "Sub", "Tile", "Transpose", "Unsqueeze", "Where",
    "Xor",
))
# Ops that make a tensor whose size an operand decides: with a constant operand (an initializer or a
# Constant node), that size is the file author's choice, bounded here before anything runs (an
# export's own constants are small; its large shapes come from the pair's size at run time).
SIZE_OPERANDS = {"ConstantOfShape": 0, "Expand": 1, "Tile": 1, "Resize": 3}
# 256 M elements (1 GiB of float32): a static export at the largest export size (8192x8192) holds
# constant shapes up to ~2e8 elements (the 1/4-resolution cost volume)
MAX_CONSTANT_ELEMENTS = 1 << 28
MAX_TILE_FACTOR = 1 << 12
# Nodes whose inputs are all constants are evaluated while the model loads (OpenVINO and TensorRT
# fold them; onnxruntime's ConstantFolding is turned off in runtime.ort_session), before any
# run-time bound applies. Static exports keep dozens of such nodes (elementwise ops on the padding
# and sampling grids, each linear in its tensors), never one of these, whose cost grows faster than
# their tensors: a chain of constant MatMuls computes for minutes from a few KB.
SUPERLINEAR_OPS = frozenset(("MatMul", "Gemm", "Conv", "ConvTranspose"))
ONNX_DTYPES = {1: "float32", 2: "uint8", 10: "float16", 11: "float64", 6: "int32", 7: "int64"}


class ModelFileError(StereoRiskError):
    """A model file that is refused before it is run; the message says why."""


class CorruptModelFile(ModelFileError):
    """Bytes that are not a well-formed model file at all (truncated, another format)."""


# --- ONNX ------------------------------------------------------------------------------------------

def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise CorruptModelFile("truncated or corrupt protobuf (bad varint)")
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7


def _fields(buf: bytes, start: int, end: int):
    """``(field number, wire type, value)`` of one protobuf message in ``buf[start:end]``; for
    length-delimited fields the value is the ``(begin, end)`` span, for varints the number."""
    i = start
    while i < end:
        key, i = _varint(buf, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
            yield num, wire, value
        elif wire == 2:
            n, i = _varint(buf, i)
            if i + n > end:
                raise CorruptModelFile("truncated or corrupt protobuf (a field runs past its message)")
            yield num, wire, (i, i + n)
            i += n
        elif wire in (1, 5):
            i += 8 if wire == 1 else 4
            if i > end:
                raise CorruptModelFile("truncated or corrupt protobuf")
        else:
            raise CorruptModelFile(f"corrupt protobuf (wire type {wire})")


def _text(buf: bytes, span: tuple[int, int]) -> str:
    return bytes(buf[span[0]:span[1]]).decode("utf-8", "replace")


@dataclass
class OnnxScan:
    """What :func:`scan_onnx` read: ``metadata`` (``metadata_props``), ``ops`` (``domain::op_type``
    of every node, sub-graphs and functions included), graph ``inputs`` as ``(name, dtype, dims)``
    (a dim is an int or a symbolic name), ``outputs`` names, and ``external_data``."""

    metadata: dict[str, str] = field(default_factory=dict)
    ops: set[str] = field(default_factory=set)
    inputs: list[tuple[str, str, list]] = field(default_factory=list)
    outputs: list[str] = field(default_factory=list)
    external_data: bool = False
    training_info: bool = False
    constants: dict[str, list[int]] = field(default_factory=dict)  # small int tensors by name
    elements: dict[str, int] = field(default_factory=dict)  # elements of every constant tensor (dense) by name
    nodes: list[tuple[str, list[str], list[str]]] = field(default_factory=list)  # top graph: (op, inputs, outputs)
    size_operands: list[tuple[str, str]] = field(default_factory=list)  # (op, operand) of SIZE_OPERANDS


def _tensor_is_external(buf: bytes, span) -> bool:
    # TensorProto.data_location (14) == EXTERNAL (1), or any external_data (13) entry: onnxruntime
    # follows the entries' location whatever data_location says
    return any((n == 14 and w == 0 and v == 1) or (n == 13 and w == 2) for n, w, v in _fields(buf, *span))


def _sparse_is_external(buf: bytes, span) -> bool:
    # SparseTensorProto: values (1) and indices (2) are TensorProtos, each may point at a file
    return any(n in (1, 2) and w == 2 and _tensor_is_external(buf, v) for n, w, v in _fields(buf, *span))


def _attribute_is_external(buf: bytes, span) -> bool:
    """Whether an AttributeProto's tensors read a file: t (5), tensors (10), sparse_tensor (22),
    sparse_tensors (23)."""
    return any(w == 2 and ((n in (5, 10) and _tensor_is_external(buf, v)) or (n in (22, 23) and _sparse_is_external(buf, v)))
               for n, w, v in _fields(buf, *span))


def _dims_elements(buf: bytes, span, field_no: int) -> int:
    """The element count of the dims (``field_no``: TensorProto 1, SparseTensorProto 3) of a tensor."""
    count = 1
    for n, w, v in _fields(buf, *span):
        if n == field_no and w == 0:
            count *= max(v if v < 1 << 63 else 0, 0)
        elif n == field_no and w == 2:  # packed
            i = v[0]
            while i < v[1]:
                x, i = _varint(buf, i)
                count *= max(x if x < 1 << 63 else 0, 0)
    return count


def _tensor_name(buf: bytes, span, field_no: int = 8) -> str:
    return next((_text(buf, v) for n, w, v in _fields(buf, *span) if n == field_no and w == 2), "")


def _sparse_elements(buf: bytes, span) -> tuple[str, int]:
    """``(name, dense elements)`` of a SparseTensorProto (its name is that of its values, 1)."""
    name = next((_tensor_name(buf, v) for n, w, v in _fields(buf, *span) if n == 1 and w == 2), "")
    return name, _dims_elements(buf, span, 3)


def _int_tensor(buf: bytes, span) -> tuple[str, list[int]] | None:
    """``(name, values)`` of an int64/int32 TensorProto with at most 64 values (shapes, repeats),
    else None."""
    name, dtype, raw, ints = "", 0, b"", []
    for n, w, v in _fields(buf, *span):
        if n == 2 and w == 0:
            dtype = v
        elif n == 8 and w == 2:
            name = _text(buf, v)
        elif n == 9 and w == 2:
            raw = bytes(buf[v[0]:v[1]])
        elif n == 7 and w == 2:  # packed int64_data
            i = v[0]
            while i < v[1] and len(ints) <= 64:
                x, i = _varint(buf, i)
                ints.append(x - (1 << 64) if x >= 1 << 63 else x)
        elif n == 7 and w == 0:
            ints.append(v - (1 << 64) if v >= 1 << 63 else v)
    if dtype not in (6, 7):
        return None
    if raw:
        width = 8 if dtype == 7 else 4
        if len(raw) > 64 * width:
            return None
        ints = [int.from_bytes(raw[k:k + width], "little", signed=True) for k in range(0, len(raw) - width + 1, width)]
    return (name, ints) if len(ints) <= 64 else None


def _scan_node(buf: bytes, span, scan: OnnxScan, depth: int) -> None:
    op, domain, inputs, outputs, value, elements = "", "", [], [], None, 0
    for n, w, v in _fields(buf, *span):
        if n == 4 and w == 2:
            op = _text(buf, v)
        elif n == 7 and w == 2:
            domain = _text(buf, v)
        elif n == 1 and w == 2:
            inputs.append(_text(buf, v))
        elif n == 2 and w == 2:
            outputs.append(_text(buf, v))
        elif n == 5 and w == 2:  # AttributeProto: g (6), graphs (11); tensors: _attribute_is_external
            for an, aw, av in _fields(buf, *v):
                if an in (6, 11) and aw == 2:
                    _scan_graph(buf, av, scan, depth + 1, top=False)
                elif an == 5 and aw == 2:  # a Constant's value
                    value = _int_tensor(buf, av)
                    elements = _dims_elements(buf, av, 1)
                elif an == 22 and aw == 2:  # a Constant's sparse_value: densified when loaded
                    elements = _sparse_elements(buf, av)[1]
                elif an in (7, 8, 9) and aw in (0, 1, 2, 5):  # value_ints / value_floats / value_strings
                    elements += 1 if aw != 2 else max(1, (av[1] - av[0]) // 4)
            scan.external_data |= _attribute_is_external(buf, v)
    scan.ops.add(f"{domain}::{op}" if domain not in ("", "ai.onnx") else op)
    if op == "Constant" and value is not None and outputs:
        scan.constants[outputs[0]] = value[1]
    if op == "Constant" and outputs:
        scan.elements[outputs[0]] = elements
    if depth == 0:
        scan.nodes.append((op if domain in ("", "ai.onnx") else f"{domain}::{op}", inputs, outputs))
    if op in SIZE_OPERANDS and domain in ("", "ai.onnx"):
        k = SIZE_OPERANDS[op]
        if len(inputs) > k and inputs[k]:
            scan.size_operands.append((op, inputs[k]))


def _value_info(buf: bytes, span) -> tuple[str, str, list]:
    name, dtype, dims = "", "?", []
    for n, w, v in _fields(buf, *span):
        if n == 1 and w == 2:
            name = _text(buf, v)
        elif n == 2 and w == 2:  # TypeProto.tensor_type (1)
            for tn, tw, tv in _fields(buf, *v):
                if tn != 1 or tw != 2:
                    continue
                for sn, sw, sv in _fields(buf, *tv):
                    if sn == 1 and sw == 0:
                        dtype = ONNX_DTYPES.get(sv, f"onnx type {sv}")
                    elif sn == 2 and sw == 2:  # TensorShapeProto.dim (1): dim_value (1) | dim_param (2)
                        for dn, dw, dv in _fields(buf, *sv):
                            if dn == 1 and dw == 2:
                                dim: int | str = "?"
                                for xn, xw, xv in _fields(buf, *dv):
                                    dim = xv if (xn == 1 and xw == 0) else (_text(buf, xv) if xn == 2 and xw == 2 else dim)
                                dims.append(dim)
    return name, dtype, dims


def _scan_graph(buf: bytes, span, scan: OnnxScan, depth: int, top: bool) -> None:
    if depth > 8:
        raise ModelFileError("graphs nested deeper than 8 levels")
    for n, w, v in _fields(buf, *span):
        if w != 2:
            continue
        if n == 1:
            _scan_node(buf, v, scan, depth)
        elif n == 5 and _tensor_is_external(buf, v):  # initializer
            scan.external_data = True
        elif n == 5:
            const = _int_tensor(buf, v)
            if const is not None:
                scan.constants[const[0]] = const[1]
            scan.elements[_tensor_name(buf, v)] = _dims_elements(buf, v, 1)
        elif n == 15 and _sparse_is_external(buf, v):  # sparse_initializer
            scan.external_data = True
        elif n == 15:
            name, count = _sparse_elements(buf, v)
            scan.elements[name] = count
        elif top and n == 11:
            scan.inputs.append(_value_info(buf, v))
        elif top and n == 12:
            scan.outputs.append(_value_info(buf, v)[0])


def scan_onnx(data: bytes) -> OnnxScan:
    """Read the parts of an ONNX ``ModelProto`` (bytes) that decide whether it may run; a
    :class:`ModelFileError` for bytes that are not a well-formed model."""
    scan = OnnxScan()
    graphs = 0
    for n, w, v in _fields(data, 0, len(data)):
        if n == 7 and w == 2:
            graphs += 1
            _scan_graph(data, v, scan, 0, top=True)
        elif n == 14 and w == 2:  # StringStringEntryProto: key (1), value (2)
            kv = {kn: _text(data, kv_) for kn, kw, kv_ in _fields(data, *v) if kw == 2}
            scan.metadata[kv.get(1, "")] = kv.get(2, "")
        elif n == 25 and w == 2:  # FunctionProto: node (7), attribute_proto (11) defaults
            for fn, fw, fv in _fields(data, *v):
                if fn == 7 and fw == 2:
                    _scan_node(data, fv, scan, 1)
                elif fn == 11 and fw == 2:
                    scan.external_data |= _attribute_is_external(data, fv)
        elif n == 20 and w == 2:  # TrainingInfoProto: graphs that training runtimes execute
            scan.training_info = True
    if graphs != 1:
        raise CorruptModelFile("not an ONNX model (no graph)")
    return scan


def check_onnx_graph(scan: OnnxScan, input_dtype: str, outputs: tuple[str, ...]) -> None:
    """Refuse a graph that is not the contract's: control flow, external data, other inputs or outputs."""
    bad = sorted(op for op in scan.ops if op.split("::")[-1] in FORBIDDEN_OPS)
    if bad:
        raise ModelFileError(f"the graph holds control-flow operators ({', '.join(bad)}); stereorisk exports "
                             "unroll the bisection into static ops: re-export the model with 'stereorisk export'")
    if scan.external_data:
        raise ModelFileError("the graph reads tensors from external files (dense or sparse); stereorisk exports are "
                             "self-contained")
    if scan.training_info:
        raise ModelFileError("the model carries training graphs (training_info), which stereorisk exports never write")
    foreign = sorted(op for op in scan.ops if op not in ONNX_OPS)
    if foreign:
        raise ModelFileError(f"the graph uses {', '.join(ascii(op)[1:-1] for op in foreign[:5])}, which no stereorisk "
                             "export does (ONNX_OPS lists those that do): re-export the model with 'stereorisk export'")
    for op, operand in scan.size_operands:
        values = scan.constants.get(operand)
        if values is None:
            continue  # computed at run time from the pair's size: the memory check bounds that
        count = 1
        for x in values:
            count *= max(int(x), 1)
        limit = MAX_TILE_FACTOR if op == "Tile" else MAX_CONSTANT_ELEMENTS
        if count > limit or any(x < -1 for x in values):
            raise ModelFileError(f"a {op} node makes a tensor of {count:.3g} elements from a constant shape, more than "
                                 "any stereorisk export: the file would exhaust memory before it ran")
    check_constant_nodes(scan)
    names = [i[0] for i in scan.inputs]
    if names != ["left", "right"]:
        raise ModelFileError(f"graph inputs are {names}, the contract's are ['left', 'right']")
    for name, dtype, dims in scan.inputs:
        if dtype != input_dtype or len(dims) != 4 or dims[1] not in (3, "?"):
            raise ModelFileError(f"graph input {name!r} is {dtype} {dims}; the contract says {input_dtype} [B,3,H,W]")
    if tuple(scan.outputs) != tuple(outputs):
        raise ModelFileError(f"graph outputs are {scan.outputs}, the metadata says {list(outputs)}")


def check_constant_nodes(scan: OnnxScan) -> None:
    """Refuse work a runtime would do while loading the model: a :data:`SUPERLINEAR_OPS` node whose
    inputs are all constants (initializers, Constant nodes and what they derive), or constant
    tensors of more than MAX_CONSTANT_ELEMENTS elements in all (sparse ones counted densified,
    as runtimes load them)."""
    if sum(scan.elements.values()) > MAX_CONSTANT_ELEMENTS:
        raise ModelFileError(f"the model's constants come to more than {MAX_CONSTANT_ELEMENTS:.3g} elements "
                             "(initializers and sparse tensors densified), more than any stereorisk export: "
                             "the file would exhaust memory while it loads")
    constant = set(scan.elements)
    for op, inputs, outputs in scan.nodes:
        given = [i for i in inputs if i]
        if op != "Constant" and not (given and all(i in constant for i in given)):
            continue
        if op in SUPERLINEAR_OPS:
            article = "an" if op[:1] in "AEIOU" else "a"
            raise ModelFileError(f"{article} {op} node computes from constants alone, which a runtime evaluates while "
                                 "loading the model, beyond any bound; no stereorisk export has one (the exporter "
                                 "folds them): re-export the model with 'stereorisk export'")
        constant.update(outputs)


# --- torch.export archives -------------------------------------------------------------------------

# The members of a static stereorisk .pt2 (torch 2.6-2.13 layout), relative to the archive's folder.
_PT2_MEMBERS = re.compile(r"(archive_format|archive_version|byteorder|version|\.data/version|\.data/serialization_id"
                          r"|extra/[\w.-]+|models/model\.json|data/sample_inputs/model\.pt"
                          r"|data/weights/(weight_\d+|model_weights_config\.json)"
                          r"|data/constants/(tensor_\d+|model_constants_config\.json))")
# Every operator a stereorisk .pt2 calls, and nothing else: the union over the architectures (ours
# tiny/small/paper with either features, ACVNet, GwcNet-g/gc), heads, solvers, kernels, outputs and input dtypes that
# 'stereorisk export --pt2' writes (tests/test_untrusted.py re-derives it from fresh exports). Not the aten namespace:
# that holds aten.from_file(shared=True) + aten.copy_, a write to any file the process can open.
PT2_ATEN_OPS = frozenset((
    "__and__.Tensor", "__or__.Tensor", "_assert_tensor_metadata.default", "abs.default", "add.Tensor",
    "addcmul.default", "alias.default", "amax.default", "amin.default", "any.default", "arange.default",
    "avg_pool2d.default", "batch_norm.default", "bmm.default", "cat.default", "clamp.default",
    "clamp_max.default", "clamp_min.default", "clamp_min_.default", "conv2d.default", "conv3d.default",
    "conv_transpose3d.input", "detach.default", "div.Tensor", "div.Tensor_mode", "erf.default",
    "exp.default", "expand.default", "expand_as.default", "floor.default", "full_like.default",
    "gather.default", "ge.Scalar", "grid_sampler.default", "gt.Scalar", "le.Scalar", "linear.default",
    "log.default", "matmul.default", "max_pool2d.default", "maximum.default", "mean.dim",
    "minimum.default", "mul.Tensor", "nan_to_num.default", "ne.Scalar", "neg.default", "ones_like.default",
    "pad.default", "permute.default", "reciprocal.default", "relu.default", "relu6.default", "relu_.default",
    "repeat.default", "reshape.default", "rsub.Scalar", "select.int", "sigmoid.default", "sign.default",
    "slice.Tensor", "softmax.int", "special_erfc.default", "sqrt.default", "stack.default", "sub.Tensor",
    "sum.dim_IntList", "to.dtype", "transpose.int", "unbind.int", "unsqueeze.default",
    "upsample_bilinear2d.vec", "upsample_nearest2d.vec", "upsample_trilinear3d.vec", "view.default",
    "where.self", "zeros.default", "zeros_like.default",
))
PT2_TARGETS = frozenset({f"torch.ops.aten.{op}" for op in PT2_ATEN_OPS} |
                        {"torch.ops.higher_order.wrap_with_autocast", "_operator.getitem"})
MAX_PT2_MEMBERS = 100_000


def _walk(obj, key: str = ""):
    """``(key, value)`` of every entry in nested JSON (lists carry their parent's key)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield k, v
            yield from _walk(v, k)
    elif isinstance(obj, list):
        for v in obj:
            yield from _walk(v, key)


def check_torchscript(path: str | Path, trusted: bool) -> None:
    """Refuse a TorchScript file unless ``trusted`` (see the module docstring)."""
    if not trusted:
        raise ModelFileError(f"{Path(path).name}: a TorchScript file runs code from the file while it loads, which "
                             "stereorisk cannot rule out; run an .onnx or .pt2 export instead, or pass --trust-model "
                             "if you made this file")


def canonical_members(zf: zipfile.ZipFile) -> list[zipfile.ZipInfo]:
    """The members of ``zf`` when each name means the same to every zip reader, else a
    :class:`ModelFileError`.

    Python's ``zipfile`` cuts a name at a NUL byte and decodes non-UTF-8-flagged names as cp437,
    while torch's reader (miniz) compares raw bytes: an archive holding ``NAME`` and ``NAME\\0x``
    would be checked on one member and loaded from the other. So: ASCII only, no NUL, no
    backslash, no empty, ``.`` or ``..`` component, no leading ``/``, and no name twice. The count
    is bounded before the names are walked.
    """
    infos = zf.infolist()
    if len(infos) > MAX_PT2_MEMBERS:
        raise ModelFileError(f"the archive holds {len(infos)} members, more than any stereorisk export")
    seen: set[str] = set()
    for info in infos:
        raw = info.orig_filename
        parts = raw.split("/")
        if raw != info.filename or not raw.isascii() or not raw.isprintable() or "\\" in raw or raw.startswith("/") \
                or any(part in ("", ".", "..") for part in parts):
            raise ModelFileError(f"the archive holds a member named {ascii(raw)[:100]}, which zip readers resolve "
                                 "differently (NUL, non-ASCII, '..' or an empty component); stereorisk exports never "
                                 "write such names: re-export the model")
        if raw in seen:
            raise ModelFileError(f"the archive holds two members named {ascii(raw)[:100]}; a zip reader may check "
                                 "one and load the other: re-export the model")
        seen.add(raw)
    return infos


def stored_members(zf: zipfile.ZipFile, what: str) -> list[zipfile.ZipInfo]:
    """:func:`canonical_members` of an archive that torch wrote (``.pt``, ``.pt2``): torch never
    compresses, so a compressed member is refused before anything inflates it (a 26.9 MB
    checkpoint inflated to 3.4 GB; torch's reader inflates what it finds), and a stored member's
    two declared sizes must agree: what is read is then bounded by the file's own size."""
    infos = canonical_members(zf)
    for info in infos:
        if info.compress_type != zipfile.ZIP_STORED or info.file_size != info.compress_size:
            raise ModelFileError(f"the {what} holds a compressed member ({ascii(info.filename)[:80]}), which torch "
                                 "never writes: an archive that inflates to more than its size is refused")
    return infos


def check_pt2(path: str | Path) -> None:
    """Refuse a ``.pt2`` archive unless loading it cannot run code (see the module docstring).

    Needs torch only to try the sample inputs with ``weights_only=True`` (the safe unpickler).
    """
    path = Path(path)
    if path.stat().st_size > MAX_MODEL_BYTES:
        raise ModelFileError(f"{path.stat().st_size / 2**30:.1f} GiB is larger than any stereorisk export")
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise CorruptModelFile(f"not a torch.export archive ({exc})") from None
    with zf:
        infos = stored_members(zf, "archive")
        if len(infos) > MAX_PT2_MEMBERS or sum(i.file_size for i in infos) > MAX_MODEL_BYTES:
            raise ModelFileError("the archive is larger than any stereorisk export")
        roots = {i.filename.split("/", 1)[0] for i in infos}
        if len(roots) != 1:
            raise CorruptModelFile("not a torch.export archive (several top-level folders)")
        root = roots.pop() + "/"
        for info in infos:
            rel = info.filename[len(root):]
            if not _PT2_MEMBERS.fullmatch(rel):
                raise ModelFileError(f"the archive holds {rel!r}, which a static stereorisk export never writes "
                                     "(pickled objects, compiled code or a legacy layout); re-export the model")

        def config(rel: str) -> dict:
            try:
                return json.loads(zf.read(root + rel)).get("config", {})
            except (KeyError, ValueError, AttributeError):
                raise ModelFileError(f"unreadable {rel}") from None

        for rel, prefix in (("data/weights/model_weights_config.json", "weight_"),
                            ("data/constants/model_constants_config.json", "tensor_")):
            if root + rel not in zf.namelist():
                continue
            for name, entry in config(rel).items():
                if not isinstance(entry, dict) or entry.get("use_pickle") is not False or \
                        not str(entry.get("path_name", "")).startswith(prefix):
                    raise ModelFileError(f"{name!r} is stored as a pickle, which loading would execute; "
                                         "stereorisk exports store raw tensors: re-export the model")
        try:
            program = json.loads(zf.read(root + "models/model.json"))
        except (KeyError, ValueError):
            raise ModelFileError("no readable models/model.json") from None
        if not isinstance(program, dict) or program.get("guards_code") or program.get("range_constraints"):
            raise ModelFileError("the program carries guard code or symbolic shapes, which loading would execute; "
                                 "stereorisk .pt2 exports are static: re-export the model")
        for key, value in _walk(program):
            if key == "expr_str":
                raise ModelFileError("the program carries symbolic-shape expressions, which loading would evaluate; "
                                     "stereorisk .pt2 exports are static: re-export the model")
            if key == "target" and isinstance(value, str) and value not in PT2_TARGETS:
                raise ModelFileError(f"the program calls {ascii(value)[:80]}, which no stereorisk export calls "
                                     "(PT2_TARGETS lists those that do): re-export the model")
        sample = root + "data/sample_inputs/model.pt"
        if sample in zf.namelist():
            import torch

            try:  # torch.export.load retries a failure here with weights_only=False: never let it
                torch.load(io.BytesIO(zf.read(sample)), weights_only=True)
            except Exception:  # noqa: BLE001 - any failure of the safe unpickler means refuse
                raise ModelFileError("its sample inputs are not plain tensors (a pickle that loading would execute); "
                                     "re-export the model") from None
