"""Running exported models without torch: one module per idea, their names re-exported here.

Everything a deployment needs and nothing more: an ``.onnx`` model runs through onnxruntime (or
OpenVINO) with numpy arrays end to end, and this package imports no torch (``.ts`` and ``.pt2``
files, which need libtorch anyway, import it when opened; so do ``.pt`` checkpoints in
:mod:`~stereorisk.runtime.predict`).

- :mod:`~stereorisk.runtime.contract`: the metadata contract an exported file carries, written by
  ``stereorisk.export`` and checked before any run.
- :mod:`~stereorisk.runtime.inputs`: what a pair must be, and the right/bottom replicate padding.
- :mod:`~stereorisk.runtime.info`: :class:`ModelInfo`, what a predictor says about its model.
- :mod:`~stereorisk.runtime.devices`: ``auto | cpu | cuda | tensorrt | openvino``, onnxruntime
  sessions and OpenVINO runners (:mod:`~stereorisk.runtime.ov_backend`), checked for the provider
  they really got.
- :mod:`~stereorisk.runtime.bounds`: memory and CPU-time estimates, the bounds each run is held to.
- :mod:`~stereorisk.runtime.exported`: opening a checked file into a runnable :class:`Opened`.
- :mod:`~stereorisk.runtime.sgbm`: the classical baseline (OpenCV's SGBM), and
  :mod:`~stereorisk.runtime.predict`: the :class:`~stereorisk.runtime.predict.Predictor` that infer,
  eval and submit share (exports, ``.pt`` checkpoints, SGBM).

May import: the basics (``stereorisk.config``, ``errors``, ``limits``, ``modelfile``, ``io``,
``matching``, ``holefill``) at module level; ``nn`` only inside the Predictor's ``.pt`` path, with
torch. Never ``train``, ``camera``, ``evaluation``, export or cli. Inside the package, each module
imports only those listed before it here (ov_backend, contract, inputs and info import none of them;
predict imports them all), checked by import-linter.
"""

from stereorisk.limits import address_space_at_most  # noqa: F401 - re-exported
from stereorisk.runtime.ov_backend import openvino_core  # noqa: F401 - the process's one OpenVINO Core
from stereorisk.runtime.contract import (ARCH_NAMES, EXPORTED_SUFFIXES, FORMAT, FORMAT_VERSION, INPUT_LAYOUT,  # noqa: F401
                                         INPUTS, MAX_DISP_LIMIT, MAX_EXPORT_SIDE, MAX_ITERS, MAX_RISK_SCALE,
                                         OUTPUT_NAMES, ContractError, check_contract, contract_metadata,
                                         risk_scale_ok)
from stereorisk.runtime.inputs import MIN_SIZE, Padding, check_pair  # noqa: F401
from stereorisk.runtime.info import ModelInfo  # noqa: F401
from stereorisk.runtime.devices import (CUDA_EXTRA_HINT, CUDA_OPTIONS, DEVICES, OPENVINO_EXTRA_HINT,  # noqa: F401
                                        ORT_WHEELS, PRECISIONS, RUNTIME_EXTRA_HINT, TENSORRT_CACHE, DeviceError, check_device,
                                        cpu_supports_bf16, device_candidates, import_onnxruntime, onnxruntime_wheels,
                                        openvino_available,
                                        openvino_bf16_available, openvino_min_side, openvino_model,
                                        ort_session, tensorrt_cache_dir, torch_device)
from stereorisk.runtime.bounds import (CPU_FACTOR, CPU_FLOOR_S, RUN_HEADROOM, ModelRunError,  # noqa: F401
                                       available_memory_bytes, check_memory, cpu_seconds_at_most,
                                       pair_cpu_seconds, pair_memory_bytes, run_cpu_seconds_at_most,
                                       run_error)
from stereorisk.runtime.exported import Opened, OutputsRunner, open_exported  # noqa: F401
