"""The job an ``infer --ray`` run carries to its actors, and its dataset rows (pairs, video ranges) and their output names."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable

from stereorisk.infer.outputs import output_paths
from stereorisk.pairs import Pair
from stereorisk.infer.processing import InferSettings
from stereorisk.infer.ray.common import is_uri
from stereorisk.runtime.options import PredictorOptions


VIDEO_CHUNK = 32  # frames per dataset row of a video: each actor decodes its range itself

@dataclass
class ClusterJob:
    """Everything an actor needs (pickled to each): the model (``model``: a spec as ``infer --model``
    takes it, None for the shipped default, a shipped model's name becomes its file; ``model_bytes``: the file's bytes, shipped through Ray's
    object store so that nodes need no shared copy), how to open it, the per-pair
    settings, the calibration / rectifier objects (already read and checked by the driver), the
    output root (a path or a URI) and ``force``."""

    model: str | None
    options: PredictorOptions
    settings: InferSettings
    out: str
    force: bool = False
    calibration: Any = None
    rectifier: Any = None
    model_bytes: Any = None  # a ray ObjectRef of the file's bytes, or None

    def __post_init__(self) -> None:
        from stereorisk.runtime.predict import resolve_model

        if self.model is not None:  # a shipped model by name: its file, shipped to the actors as any file is
            self.model = str(resolve_model(self.model, self.options.precision))

    def identity(self, rows: list[dict]) -> dict[str, Any]:
        """What a resumed run must share with the run that wrote the manifest."""
        keys = hashlib.sha256("\n".join(k for r in rows for k in _row_keys(r)).encode()).hexdigest()
        opts = {k: v for k, v in sorted(self.options.as_dict().items()) if k != "threads"}
        return {"model": self.model or "(shipped)", "model_sha256": self._model_digest(),
                "formats": list(self.settings.formats), "settings": _jsonable(asdict(self.settings)),
                "options": _jsonable(opts), "calibration": self.calibration is not None,
                "rectify": self.rectifier is not None, "pairs": sum(len(_row_keys(r)) for r in rows), "pairs_sha256": keys}

    def _model_digest(self) -> str:
        from stereorisk.runtime.predict import default_model, split_model_spec

        if self.model is not None and self.model.lower() == "sgbm":
            return "sgbm"
        path = split_model_spec(self.model)[1] if self.model else default_model(self.options.precision)
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        return h.hexdigest()


def _jsonable(d: dict) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def image_rows(pairs: Iterable[Pair | tuple[str, str, str]], formats: Iterable[str]) -> list[dict]:
    """Dataset rows of image pairs (local :class:`Pair` s or :func:`uri_pairs`' tuples): the key, the
    two files and the output files' ``rel`` paths, as a local run names them."""
    formats = list(formats)
    rows = []
    for p in pairs:
        key, left, right = (p.key or p.left.name, _absolute(p.left), _absolute(p.right)) if isinstance(p, Pair) else p
        rows.append({"kind": "image", "key": key, "left": left, "right": right, "start": 0, "count": 1,
                     "targets": json.dumps(_targets(key, formats))})
    return rows


def video_rows(pairs: list[Pair], left: Path, right: Path | None, sbs: bool, formats: Iterable[str],
               chunk: int | None = None) -> list[dict]:
    """Dataset rows of a video's frames (:func:`~stereorisk.pairs.video_pairs`' ``pairs``), in
    ranges of ``chunk`` frames (default :data:`VIDEO_CHUNK`); each row lists its frames' output files."""
    formats = list(formats)
    chunk = chunk or VIDEO_CHUNK
    rows = []
    for start in range(0, len(pairs), chunk):
        part = pairs[start:start + chunk]
        rows.append({"kind": "sbs" if sbs else "video", "key": part[0].key, "left": _absolute(left),
                     "right": _absolute(right) if right is not None else "", "start": start, "count": len(part),
                     "targets": json.dumps({p.key: _targets(p.key, formats) for p in part})})
    return rows


def bag_rows(bag, formats: Iterable[str], chunk: int | None = None) -> list[dict]:
    """Dataset rows of a ROS 2 bag's pairs (:class:`~stereorisk.pairs.rosbag.BagPairs`), in ranges
    of ``chunk`` pairs (default :data:`VIDEO_CHUNK`): each row names its pairs' stamps and the record
    times of their frames, so that an actor reads only that stretch of the bag."""
    formats = list(formats)
    chunk = chunk or VIDEO_CHUNK
    rows = []
    for start in range(0, len(bag.pairs), chunk):
        part = bag.pairs[start:start + chunk]
        rows.append({"kind": "bag", "key": part[0].key, "left": _absolute(part[0].left), "right": json.dumps(bag.topics),
                     "start": start, "count": len(part),
                     "targets": json.dumps({p.key: _targets(p.key, formats) for p in part}),
                     "frames": json.dumps({p.key: [bag.stamps[p.key], bag.recorded[p.key]] for p in part})})
    return rows


def _absolute(path: str | os.PathLike) -> str:
    """A local path made absolute (an actor's working folder is not the driver's on another node); URIs as they are."""
    return str(path) if is_uri(path) else os.path.abspath(path)


def _targets(key: str, formats: list[str]) -> dict[str, str]:
    return {f: p.as_posix() for f, p in output_paths(Pair(Path(key), Path(key), key), Path("."), formats).items()}


def _row_targets(row: dict) -> dict[str, dict[str, str]]:
    """``{key: {format: rel}}`` of a row's pairs."""
    targets = json.loads(row["targets"])
    return {row["key"]: targets} if row["kind"] == "image" else targets


def _row_keys(row: dict) -> list[str]:
    return list(_row_targets(row))
