"""The one table from the library's parameter names to the command line's flags.

Library messages name what the caller set by its parameter, in single backticks (`max_risk`,
`device` cpu, `check=False`), so that they read right from Python; on the terminal every
printed line goes through :func:`as_flags`, which writes the flag instead (``--max-risk``,
``--device cpu``, ``--no-check``). A command line quoted in a message (``'stereorisk export --onnx
--int8'``) is a command, not a parameter, and is printed as it is. Backticked words that are not in
the table (a file name, code) are left alone. tests/test_flags.py checks that every parameter a
library message names has its flag here and that no library message names a flag itself.
"""

from __future__ import annotations

import re

# parameter (or ``parameter=value``) -> the flag that sets it. Where the two spellings differ
# only by ``_`` / ``-`` the flag is still listed: the table is the one place that says it.
FLAGS: dict[str, str] = {
    # the model and where it runs (runtime.PredictorOptions)
    "model": "--model", "device": "--device", "precision": "--precision",
    "trust_model": "--trust-model", "iters": "--iters", "head": "--head", "solver": "--solver",
    "kernel": "--kernel", "sigma": "--sigma", "tol": "--tol", "beta": "--beta", "risk": "--risk",
    "interval": "--interval", "quantile": "--quantile", "sgbm_range": "--sgbm-range",
    # infer (infer.InferRequest)
    "out": "--out", "formats": "--format", "color_max": "--color-max", "swap": "--swap", "scale": "--scale",
    "sbs": "--sbs", "video": "--video", "calib": "--calib", "rectify": "--rectify",
    "max_depth_uncertainty": "--max-depth-uncertainty", "max_risk": "--max-risk", "check=False": "--no-check",
    "force": "--force", "ray": "--ray", "ray_actors": "--ray-actors", "ray_cpus_per_actor": "--ray-cpus-per-actor",
    "resume": "--resume", "left_topic": "--left-topic", "right_topic": "--right-topic", "left_info": "--left-info",
    "right_info": "--right-info", "stamp_tolerance": "--stamp-tolerance", "bag_out": "--bag-out", "rerun": "--rerun",
    # eval, submit and validate (evaluation.EvalRequest, validate_zip)
    "predictions": "--predictions", "json_out": "--json", "sceneflow_pass": "--pass", "plots": "--plots",
    "official": "--official", "limit": "--limit", "data": "--data", "textures": "--textures",
    # export (stereorisk.export.ExportConfig; `onnx`, `torchscript`, `pt2`: its formats)
    "onnx": "--onnx", "torchscript": "--torchscript", "pt2": "--pt2", "weights": "--weights", "height": "--height",
    "width": "--width", "dynamic": "--dynamic", "opset": "--opset", "exporter": "--exporter",
    "input_dtype": "--input-dtype", "range_opening": "--range-opening", "risk_edge": "--risk-edge", "fp16": "--fp16", "int8": "--int8",
    "int8_scenes": "--int8-scenes", "check_bf16": "--check-bf16", "calibrate_interval": "--calibrate-interval",
    # calibrate (camera.rig.Board, calibration_views)
    "board": "--board", "square": "--square", "marker": "--marker", "dictionary": "--dictionary", "every": "--every",
    # train (train.Recipe fields; those without a flag of their own are set with --set)
    "preset": "--preset", "init": "--init", "lr": "--lr", "batch_size": "--batch-size", "grad_accum": "--grad-accum",
    "crop": "--crop", "stop_after": "--stop-after", "clip": "--set clip", "amp=bf16": "--set amp=bf16",
    "amp=off": "--set amp=off", "teacher": "--set teacher",
}

_NAMED = re.compile(r"(?<!`)`([a-z][a-z0-9_]*(?:=[A-Za-z0-9]+)?)`(?!`)")


def as_flags(text: str) -> str:
    """``text`` with each backticked parameter of :data:`FLAGS` written as its flag."""
    if "`" not in text:
        return text
    return _NAMED.sub(lambda m: FLAGS.get(m.group(1), m.group(0)), text)
