"""The torch archives: the ``.pt2`` (torch.export) member and operator check, the zip members every
reader resolves alike, and TorchScript's trust rule (:mod:`stereorisk.modelfile`)."""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path

from stereorisk.modelfile.errors import MAX_MODEL_BYTES, CorruptModelFile, ModelFileError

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
                             "stereorisk cannot rule out; run an .onnx or .pt2 export instead, or pass `trust_model` "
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
