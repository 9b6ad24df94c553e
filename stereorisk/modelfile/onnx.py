"""The ONNX graph scan: a small protobuf wire-format reader (the ``onnx`` package is not part of the
runtime install) for the contract, every node's operator, the graph's inputs and outputs and any
external data, and the checks on what it found (:mod:`stereorisk.modelfile`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from stereorisk.modelfile.errors import CorruptModelFile, ModelFileError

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
