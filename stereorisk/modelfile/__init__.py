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

The ONNX side is :mod:`stereorisk.modelfile.onnx`, the torch archives :mod:`stereorisk.modelfile.archive`;
every name is importable from here, as before the split.
"""

from __future__ import annotations

from stereorisk.modelfile.archive import (MAX_PT2_MEMBERS, PT2_ATEN_OPS, PT2_TARGETS, canonical_members, check_pt2,
                                          check_torchscript, stored_members)
from stereorisk.modelfile.errors import MAX_MODEL_BYTES, CorruptModelFile, ModelFileError
from stereorisk.modelfile.onnx import (FORBIDDEN_OPS, MAX_CONSTANT_ELEMENTS, MAX_TILE_FACTOR, ONNX_DTYPES, ONNX_OPS, SIZE_OPERANDS,
                                       SUPERLINEAR_OPS, OnnxScan, check_constant_nodes, check_onnx_graph, scan_onnx)

__all__ = ["FORBIDDEN_OPS", "MAX_CONSTANT_ELEMENTS", "MAX_MODEL_BYTES", "MAX_PT2_MEMBERS", "MAX_TILE_FACTOR", "ONNX_DTYPES",
           "ONNX_OPS", "PT2_ATEN_OPS", "PT2_TARGETS", "SIZE_OPERANDS", "SUPERLINEAR_OPS", "CorruptModelFile", "ModelFileError",
           "OnnxScan", "canonical_members", "check_constant_nodes", "check_onnx_graph", "check_pt2", "check_torchscript",
           "scan_onnx", "stored_members"]
