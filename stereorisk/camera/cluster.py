"""Batch inference on Ray Data (``stereorisk infer --ray``): the pairs ``infer`` would find become a Ray
dataset, an actor pool of predictors maps them (one actor per GPU where the cluster has GPUs, else
``cpus_per_actor`` CPUs each; the model file read once per actor, with the same checks as a local
run), and each actor writes the same files with the same names as a local run, through the same
:class:`~stereorisk.camera.processing.PairProcessor`.

Why Ray Data and not a job splitter of our own: it is the engine the field uses for offline batch
inference (streaming reads, backpressure, actor restarts and task retries when a node is lost), it
runs unchanged on one machine and on a cluster, and it reads object stores through pyarrow.

Resumability: the run keeps a manifest (``infer-manifest.json`` in the output folder, rewritten
atomically every two seconds while results come and at the end) naming the job (model digest, formats, options,
the pairs) and the pairs whose outputs are complete. A run that starts without ``resume`` refuses a
folder holding any of its outputs or a manifest, so every output file under a manifest was written
by that job; every file is written atomically, so one that exists is complete. ``resume`` then skips
pairs whose outputs all exist and writes only the missing files of the rest: every output is written
once. A failed pair is recorded with its reason and retried by the next ``resume``.

Inputs and outputs may be local (or shared) paths or object-store URIs (``s3://``, ``gs://``,
``file://``, anything :func:`pyarrow.fs.FileSystem.from_uri` opens); an object store has no
exclusive create, so there "never replace a file" is a check before each upload, not a guarantee
against a second writer (give each run its own output prefix).

Ray is an optional extra (``pip install 'stereorisk[ray]'``); it is imported only when a run starts.
May import what :mod:`stereorisk.camera` may.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import socket
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Iterable

from stereorisk.errors import StereoRiskError
from stereorisk.camera.infer import IMAGE_SUFFIXES, NoMorePairs, Pair, PairError, output_paths, read_pair
from stereorisk.camera.processing import InferSettings, PairProcessor
from stereorisk.io import MAX_FILE_BYTES, atomic_path
from stereorisk.errors import one_line

MANIFEST = "infer-manifest.json"
MANIFEST_KIND = "stereorisk infer --ray manifest"
VIDEO_CHUNK = 32  # frames per dataset row of a video: each actor decodes its range itself
IMAGE_BATCH = 4  # image pairs per actor task (see _run)
FLUSH_S = 2.0  # how often the manifest is rewritten while results arrive
_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


class ClusterError(StereoRiskError):
    """A Ray run that cannot start or go on (no Ray, a manifest of another job, unreachable storage)."""


def is_uri(path: str | os.PathLike) -> bool:
    """True for ``scheme://...`` (an object store or a ``file://`` URI), False for a plain path."""
    return bool(_URI.match(str(path)))


def require_ray():
    """The ``ray`` module with Ray Data, or a :class:`ClusterError` saying how to install it."""
    try:
        import ray
        import ray.data  # Ray Data is a part of ray[data]
    except ImportError:
        raise ClusterError("--ray needs Ray Data, which the base install leaves out: pip install 'stereorisk[ray]'") from None
    return ray


# --- where the files are: a local folder or an object-store prefix -----------------------------

STORE_TIMEOUT_S = 20.0  # s: an object store that has not answered its first request by then is unreachable
# What to check when a store does not answer, by URI scheme.
STORE_HINTS = {"gs": "the network and Google credentials (GOOGLE_APPLICATION_CREDENTIALS, or "
                     "'gcloud auth application-default login')",
               "s3": "the network, the endpoint and AWS credentials (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY or "
                     "~/.aws, AWS_REGION)",
               "hdfs": "the namenode address and that the cluster is reachable"}


def _answer_within(seconds: float, fn: Callable[[], Any], root: str) -> Any:
    """``fn()`` on a helper thread, or a one-line :class:`ClusterError` naming the URI's scheme and
    what to check when it has not answered within ``seconds`` (pyarrow's GCS client retries an
    unreachable store for minutes; the thread is a daemon and ends with the process)."""
    scheme = str(root).split("://", 1)[0].lower()
    box: dict[str, Any] = {}

    def call() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            box["error"] = exc

    thread = threading.Thread(target=call, name=f"{scheme}-probe", daemon=True)
    thread.start()
    thread.join(seconds)
    if thread.is_alive():
        raise ClusterError(f"{scheme}:// store {root} did not answer within {seconds:g} s; check "
                           f"{STORE_HINTS.get(scheme, 'the network and the store endpoint')}")
    if "error" in box:
        raise ClusterError(f"{scheme}:// store {root}: {one_line(box['error'], 160)}; "
                           f"check {STORE_HINTS.get(scheme, 'the URI, the network and the credentials')}") from None
    return box.get("value")


class Store:
    """A folder of outputs: a local (or shared) path, or a URI opened with :mod:`pyarrow.fs`.

    ``rel`` paths are POSIX paths below the root (``seqA/0001_disp.png``). A URI's store must answer
    a first request (its root's info) within :data:`STORE_TIMEOUT_S`, or it is a one-line error."""

    def __init__(self, root: str) -> None:
        self.root = str(root)
        self.local: Path | None = None
        if is_uri(root):
            from pyarrow import fs as pafs

            try:
                self.fs, self.base = pafs.FileSystem.from_uri(str(root))
            except Exception as exc:  # noqa: BLE001 - pyarrow raises several types for a bad URI
                raise ClusterError(f"{root}: pyarrow cannot open it ({str(exc).splitlines()[0]}); "
                                   "check the URI and that its file system's package is installed") from None
            self.base = self.base.rstrip("/")
            _answer_within(STORE_TIMEOUT_S, lambda: self.fs.get_file_info(self.base), self.root)
        else:
            self.local = Path(root)

    def path(self, rel: str) -> str:
        return str(self.local / rel) if self.local is not None else f"{self.base}/{rel}"

    def listing(self) -> set[str]:
        """Every file below the root, as ``rel`` paths (empty where the root does not exist yet)."""
        if self.local is not None:
            if not self.local.is_dir():
                return set()
            return {p.relative_to(self.local).as_posix() for p in self.local.rglob("*") if p.is_file() or p.is_symlink()}
        from pyarrow import fs as pafs

        info = self.fs.get_file_info(self.base)
        if info.type == pafs.FileType.NotFound:
            return set()
        found = self.fs.get_file_info(pafs.FileSelector(self.base, recursive=True))
        return {f.path[len(self.base) + 1:] for f in found if f.type == pafs.FileType.File}

    def exists(self, rel: str) -> bool:
        if self.local is not None:
            p = self.local / rel
            return p.exists() or p.is_symlink()
        from pyarrow import fs as pafs

        return self.fs.get_file_info(self.path(rel)).type != pafs.FileType.NotFound

    def read_text(self, rel: str, limit: int = 64 << 20) -> str | None:
        """The file's text, None where there is none; more than ``limit`` bytes is an error."""
        if not self.exists(rel):
            return None
        if self.local is not None:
            data = _read_regular(self.local / rel, limit + 1)
        else:
            with self.fs.open_input_stream(self.path(rel)) as f:
                data = f.read(limit + 1)
        if len(data) > limit:
            raise ClusterError(f"{self.path(rel)}: larger than {limit >> 20} MB; not a manifest stereorisk wrote")
        return data.decode("utf-8", errors="replace")

    def write_text(self, rel: str, text: str) -> None:
        """Replace ``rel`` with ``text`` atomically (a temporary file, then a rename / a single put)."""
        if self.local is not None:
            self.local.mkdir(parents=True, exist_ok=True)
            with atomic_path(self.local / rel) as tmp:
                tmp.write_text(text)
            return
        self.fs.create_dir(self.base, recursive=True)
        tmp = self.path(f".{rel}.tmp-{os.getpid()}")
        with self.fs.open_output_stream(tmp) as f:
            f.write(text.encode())
        self.fs.move(tmp, self.path(rel))

    def delete(self, rel: str) -> None:
        if self.local is not None:
            (self.local / rel).unlink(missing_ok=True)
        else:
            self.fs.delete_file(self.path(rel))

    def put(self, rel: str, src: Path, exclusive: bool) -> None:
        """Upload the local file ``src`` as ``rel`` (object stores; local roots are written in place)."""
        dest = self.path(rel)
        if exclusive and self.exists(rel):
            raise FileExistsError(17, "another process created this file during the run", dest)
        parent = dest.rsplit("/", 1)[0]
        self.fs.create_dir(parent, recursive=True)
        tmp = f"{parent}/.{rel.rsplit('/', 1)[-1]}.tmp-{os.getpid()}"
        with open(src, "rb") as f, self.fs.open_output_stream(tmp) as out:
            shutil.copyfileobj(f, out, 1 << 20)
        self.fs.move(tmp, dest)


def fetch(uri: str, into: Path, limit: int = MAX_FILE_BYTES) -> Path:
    """Copy the object ``uri`` to a file in ``into`` (same name), at most ``limit`` bytes: the local
    copy is then read and checked like any image file."""
    from pyarrow import fs as pafs

    filesystem, path = pafs.FileSystem.from_uri(uri)
    info = filesystem.get_file_info(path)
    if info.type != pafs.FileType.File:
        raise PairError(f"{uri}: no such file")
    if info.size is not None and info.size > limit:
        raise PairError(f"{uri}: {info.size:,} bytes, more than the {limit:,} an image may have")
    dest = into / PurePosixPath(path).name
    with filesystem.open_input_stream(path) as f, open(dest, "wb") as out:
        shutil.copyfileobj(f, out, 1 << 20)
    return dest


def uri_pairs(left: str, right: str) -> list[tuple[str, str, str]]:
    """``(key, left_uri, right_uri)`` for two image URIs or two folder URIs (matched by file name,
    as :func:`~stereorisk.camera.infer.find_pairs` matches local folders)."""
    from pyarrow import fs as pafs

    sides = []
    for uri in (left, right):
        try:
            filesystem, path = pafs.FileSystem.from_uri(uri)
        except Exception as exc:  # noqa: BLE001
            raise PairError(f"{uri}: pyarrow cannot open it ({str(exc).splitlines()[0]})") from None
        info = filesystem.get_file_info(path)
        if info.type == pafs.FileType.NotFound:
            raise PairError(f"{uri}: no such file or folder")
        sides.append((filesystem, path.rstrip("/"), info.type == pafs.FileType.Directory, uri.rstrip("/")))
    (lfs, lpath, ldir, luri), (rfs, rpath, rdir, ruri) = sides
    if ldir != rdir:
        raise PairError(f"{luri if ldir else ruri} is a folder but {ruri if ldir else luri} is not; pass two files or two folders")
    if not ldir:
        return [(PurePosixPath(lpath).name, luri, ruri)]

    def names(filesystem, path) -> set[str]:
        found = filesystem.get_file_info(pafs.FileSelector(path))
        return {PurePosixPath(f.path).name for f in found
                if f.type == pafs.FileType.File and PurePosixPath(f.path).suffix.lower() in IMAGE_SUFFIXES}

    lefts, rights = names(lfs, lpath), names(rfs, rpath)
    if not lefts:
        raise PairError(f"no images ({', '.join(IMAGE_SUFFIXES)}) found in {luri}")
    unmatched = sorted(lefts ^ rights)
    if unmatched:
        raise PairError(f"{len(unmatched)} image(s) of {luri} and {ruri} have no partner of the same name "
                        f"(e.g. {', '.join(unmatched[:3])}); pairs are matched by name")
    return [(k, f"{luri}/{k}", f"{ruri}/{k}") for k in sorted(lefts)]


# --- the job, its rows and its manifest ---------------------------------------------------------

@dataclass
class ClusterJob:
    """Everything an actor needs (pickled to each): the model (``model``: a spec as ``infer --model``
    takes it, None for the shipped one; ``model_bytes``: the file's bytes, shipped through Ray's
    object store so that nodes need no shared copy), the predictor's options, the per-pair
    settings, the calibration / rectifier objects (already read and checked by the driver), the
    output root (a path or a URI) and ``force``."""

    model: str | None
    predictor_options: dict[str, Any]
    settings: InferSettings
    out: str
    force: bool = False
    calibration: Any = None
    rectifier: Any = None
    model_bytes: Any = None  # a ray ObjectRef of the file's bytes, or None

    def identity(self, rows: list[dict]) -> dict[str, Any]:
        """What a resumed run must share with the run that wrote the manifest."""
        keys = hashlib.sha256("\n".join(k for r in rows for k in _row_keys(r)).encode()).hexdigest()
        opts = {k: v for k, v in sorted(self.predictor_options.items()) if k != "threads"}
        return {"model": self.model or "(shipped)", "model_sha256": self._model_digest(),
                "formats": list(self.settings.formats), "settings": _jsonable(asdict(self.settings)),
                "options": _jsonable(opts), "calibration": self.calibration is not None,
                "rectify": self.rectifier is not None, "pairs": sum(len(_row_keys(r)) for r in rows), "pairs_sha256": keys}

    def _model_digest(self) -> str:
        from stereorisk.runtime.predict import default_model, split_model_spec

        if self.model is not None and self.model.lower() == "sgbm":
            return "sgbm"
        path = split_model_spec(self.model)[1] if self.model else default_model(self.predictor_options.get("precision", "fp32"))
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
    """Dataset rows of a video's frames (:func:`~stereorisk.camera.video.video_pairs`' ``pairs``), in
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


# --- the actor ----------------------------------------------------------------------------------

class PairActor:
    """One model per actor (Ray Data's actor pool): constructed once with a :class:`ClusterJob`, then
    called on batches of rows; returns one result row per pair (``status``: ``done``, ``complete``
    (all its files were there), ``failed`` with its ``reason``, or ``absent``: a frame its video
    declared and did not hold)."""

    def __init__(self, job: ClusterJob) -> None:
        from stereorisk.runtime.predict import Predictor, default_model, split_model_spec

        self.job = job
        self.name = f"{socket.gethostname()}:{os.getpid()}"
        self._tmp = tempfile.TemporaryDirectory(prefix="stereorisk-actor-")
        spec: str | Path
        if job.model_bytes is not None:  # the driver's file, through the object store: one read per actor
            import ray

            arch, path = split_model_spec(job.model)
            local = Path(self._tmp.name) / "model" / path.name
            local.parent.mkdir()
            local.write_bytes(ray.get(job.model_bytes))
            spec = f"{arch}:{local}" if arch else local
        else:
            spec = job.model if job.model is not None else default_model(job.predictor_options.get("precision", "fp32"))
        predictor = Predictor.from_path(spec, **job.predictor_options)
        self.processor = PairProcessor(predictor, job.settings, job.calibration, job.rectifier)
        self.store = Store(job.out)

    def __call__(self, batch: dict[str, Any]) -> dict[str, list]:
        rows = [{k: (v[i].item() if hasattr(v[i], "item") else v[i]) for k, v in batch.items()} for i in range(len(batch["key"]))]
        results = []
        images = [r for r in rows if r["kind"] == "image"]
        if images:
            results += self._map([(r["key"], self._missing(_row_targets(r)[r["key"]]), r) for r in images], self._read_images)
        for row in rows:
            if row["kind"] != "image":
                results += self._video(row)
        out: dict[str, list] = {"key": [], "status": [], "reason": [], "seconds": [], "span": [], "actor": []}
        for result in results:
            for name, value in zip(out, (*result, self.name)):
                out[name].append(value)
        return out

    def _missing(self, paths: dict[str, str]) -> dict[str, str]:
        """The files of a pair still to write: a resumed job's files that exist were written whole by
        this job (atomically), so they are kept; ``force`` writes them all."""
        return dict(paths) if self.job.force else {f: r for f, r in paths.items() if not self.store.exists(r)}

    def _video(self, row: dict) -> list[tuple[str, str, str, float]]:
        from stereorisk.camera.video import VideoError, open_range

        targets = _row_targets(row)
        try:
            frames = open_range(Path(row["left"]), Path(row["right"]) if row["right"] else None,
                                row["kind"] == "sbs", int(row["start"]))
        except (VideoError, OSError) as exc:
            return [(key, "failed", _one_line(exc), 0.0, [0.0, 0.0]) for key in targets]
        except NoMorePairs as exc:  # the recording holds fewer frames than its header declared
            return [(key, "absent", _one_line(exc), 0.0, [0.0, 0.0]) for key in targets]
        try:  # every frame is read, complete or not: the next one read is the next frame
            return self._map([(key, self._missing(paths), None) for key, paths in targets.items()],
                             lambda item: frames.next_pair())
        finally:
            frames.close()

    def _map(self, items: list[tuple[str, dict[str, str], Any]], load: Callable) -> list[tuple[str, str, str, float]]:
        """``(key, status, reason, seconds, span)`` for each ``(key, missing files, row)`` (``seconds``
        in the model; ``span``: wall-clock ``(start, end)`` of its compute and write, epoch seconds), through
        :func:`~stereorisk.camera.infer.run_pairs` (the next pair read and the last one written on
        helper threads while the model computes, as in a local run); a pair's failure is its
        result, never the batch's. ``load(item)`` gives the pair's views; a video's ``NoMorePairs``
        ends the list (its remaining frames are ``absent``)."""
        from stereorisk.camera.infer import run_pairs

        done: dict[str, tuple] = {}

        def fetch(item):
            key, missing, _ = item
            try:
                views = load(item) if missing or item[2] is None else None  # an image pair with all its files is not read
            except NoMorePairs:
                raise
            except (ValueError, OSError, MemoryError) as exc:  # unreadable or mismatched images, a model limit
                return _Outcome("failed", _one_line(exc)), None
            return (views if missing else (_Outcome("complete"), None))

        def compute(left, right):
            if isinstance(left, _Outcome):
                return left
            t0, start = time.perf_counter(), time.time()
            try:
                return self.processor.compute(left, right), time.perf_counter() - t0, start
            except (ValueError, MemoryError) as exc:
                return _Outcome("failed", _one_line(exc))

        def sink(item, result) -> None:
            key, missing, _ = item
            if isinstance(result, _Outcome):
                done[key] = (result.status, result.reason, 0.0, [0.0, 0.0])
                return
            maps, seconds, start = result
            try:
                self._write(key, maps, missing)
                done[key] = ("done", "", seconds, [start, time.time()])
            except FileExistsError as exc:
                done[key] = ("failed", f"{exc.filename}: {exc.strerror}", 0.0, [0.0, 0.0])
            except (ValueError, OSError, MemoryError) as exc:
                done[key] = ("failed", _one_line(exc), 0.0, [0.0, 0.0])

        run_pairs(compute, items, sink, load=fetch)
        return [(key, *done.get(key, ("absent", "the video ended before this frame", 0.0, [0.0, 0.0])))
                for key, _, _ in items]

    def _write(self, key: str, maps: tuple, missing: dict[str, str]) -> None:
        job, store = self.job, self.store
        if store.local is not None:
            self.processor.write(key, maps, {f: store.local / r for f, r in missing.items()}, exclusive=not job.force)
            return
        with tempfile.TemporaryDirectory(dir=self._tmp.name) as tmp:
            local = {f: Path(tmp) / r for f, r in missing.items()}
            self.processor.write(key, maps, local)
            for f, r in missing.items():
                store.put(r, local[f], exclusive=not job.force)

    def _read_images(self, item):
        row = item[2]
        check = self.processor.size_check()
        if not (is_uri(row["left"]) or is_uri(row["right"])):
            return read_pair(Pair(Path(row["left"]), Path(row["right"]), row["key"]), check)
        with tempfile.TemporaryDirectory(dir=self._tmp.name) as tmp:
            (Path(tmp) / "l").mkdir()
            (Path(tmp) / "r").mkdir()
            left, right = (fetch(u, Path(tmp) / side) if is_uri(u) else Path(u) for u, side in ((row["left"], "l"), (row["right"], "r")))
            return read_pair(Pair(left, right, row["key"]), check)


@dataclass(frozen=True)
class _Outcome:
    """What flows through the pipeline in place of a pair's views or maps when the pair ends early."""

    status: str
    reason: str = ""


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


# --- the driver ---------------------------------------------------------------------------------

@dataclass
class ClusterSummary:
    """What a run did: pairs ``done`` (written now), ``skipped`` (complete before it began),
    ``failed`` (``{key: reason}``), ``absent`` (frames a video declared and did not hold),
    ``wall_s`` and per actor ``{name: (pairs, seconds in the model)}``."""

    total: int = 0
    done: int = 0
    skipped: int = 0
    failed: dict[str, str] = field(default_factory=dict)
    absent: int = 0
    wall_s: float = 0.0
    # wall clock (epoch s) from the first pair's compute to the last pair's write: the pool at work
    span: tuple[float, float] = (float("inf"), 0.0)
    actors: dict[str, list] = field(default_factory=dict)
    workers: int = 0
    resources: str = ""

    @property
    def fps(self) -> float:
        """Pairs written per second of the run, the actors' start included."""
        return self.done / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def steady_fps(self) -> float:
        """Pairs per second from the first pair's compute to the last pair's write (the pool at work:
        Ray's start and the actors' model loads left out; across nodes, as good as their clocks)."""
        width = self.span[1] - self.span[0]
        return self.done / width if self.done and width > 0 else 0.0


class Manifest:
    """The run's record in the output folder (see the module's docstring): its job's identity,
    the pairs complete and the pairs failed with their reasons. While a run goes on (between
    :meth:`start` and :meth:`close`) a helper thread rewrites it every :data:`FLUSH_S` seconds when
    something changed, so a run killed between two results loses at most that much of its record."""

    def __init__(self, store: Store, identity: dict) -> None:
        self.store, self.identity = store, identity
        self.done: set[str] = set()
        self.failed: dict[str, str] = {}
        self._lock = threading.Lock()
        self._dirty = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    @staticmethod
    def read(store: Store) -> dict | None:
        text = store.read_text(MANIFEST)
        if text is None:
            return None
        try:  # a manifest nests 3 levels: a deeper text is not ours (and would exhaust json's recursion)
            data = json.loads(text) if _nesting(text) <= MAX_MANIFEST_NESTING else None
        except (json.JSONDecodeError, RecursionError):
            data = None
        if not isinstance(data, dict) or data.get("kind") != MANIFEST_KIND or not isinstance(data.get("done"), list) \
                or not isinstance(data.get("job"), dict):
            raise ClusterError(f"{store.path(MANIFEST)} is not a manifest stereorisk wrote; choose another --out")
        return data

    def record(self, key: str, reason: str | None = None) -> None:
        """``key`` is complete (``reason`` None) or failed for ``reason``."""
        with self._lock:
            if reason is None:
                self.done.add(key)
                self.failed.pop(key, None)
            else:
                self.failed[key] = reason
            self._dirty = True

    def flush(self) -> None:
        """Rewrite the manifest now (atomically)."""
        with self._lock:
            text = json.dumps({"kind": MANIFEST_KIND, "version": 1, "job": self.identity,
                               "done": sorted(self.done), "failed": self.failed}, indent=1)
            self._dirty = False
        self.store.write_text(MANIFEST, text)

    def start(self) -> None:
        def loop() -> None:
            while not self._stop.wait(FLUSH_S):
                if self._dirty:
                    try:
                        self.flush()
                    except BaseException as exc:  # noqa: BLE001 - raised by close(), on the run's thread
                        self._error = exc
                        return

        self._thread = threading.Thread(target=loop, name="manifest", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the helper thread and write the final record (its error, if it had one, is raised)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.flush()
        if self._error is not None:
            raise self._error


def pair_rows(left: str, right: str, formats: Iterable[str]) -> list[dict]:
    """Dataset rows of the image pairs ``infer`` finds for ``left`` / ``right``: local files,
    folders or globs (:func:`~stereorisk.camera.infer.find_pairs`) or two file / folder URIs
    (:func:`uri_pairs`). Raises :class:`~stereorisk.camera.infer.PairError`."""
    from stereorisk.camera.infer import find_pairs

    if is_uri(left) != is_uri(right):
        raise PairError(f"{left if is_uri(left) else right} is a URI and the other side is not; pass two URIs or two paths")
    return image_rows(uri_pairs(left, right) if is_uri(left) else find_pairs(left, right), formats)


def infer_on_ray(left: str, right: str, out: str, *, model: str | None = None, formats: Iterable[str] = ("png16",),
                 address: str = "local", actors: int | None = None, cpus_per_actor: float = 1.0, resume: bool = False,
                 force: bool = False, settings: dict[str, Any] | None = None, **predictor_options: Any) -> ClusterSummary:
    """The library call of ``stereorisk infer LEFT RIGHT --ray``: every image pair of ``left`` /
    ``right`` (see :func:`pair_rows`) through an actor pool, the maps written to ``out`` (a folder
    or URI) with a local run's names. ``model``: as ``infer --model`` (None: the shipped one);
    ``settings``: :class:`~stereorisk.camera.processing.InferSettings` fields besides ``formats``;
    ``predictor_options``: :meth:`~stereorisk.runtime.predict.Predictor.from_path`'s (``device``,
    ``precision``, ``risk``, ...). See :func:`run_on_ray` for the rest."""
    formats = tuple(formats)
    predictor_options.setdefault("risk", "risk" in formats or (settings or {}).get("max_risk") is not None)
    if "interval" in formats:
        predictor_options.setdefault("interval", "auto")
    rows = pair_rows(str(left), str(right), formats)
    job = ClusterJob(model, {"device": "auto", **predictor_options}, InferSettings(formats, **(settings or {})), str(out), force)
    return run_on_ray(rows, job, address=address, actors=actors, cpus_per_actor=cpus_per_actor, resume=resume)


def _leftovers(listing: set[str], targets: dict[str, dict[str, str]]) -> list[str]:
    """The temporary files of the job's outputs in ``listing``: ``.NAME.*.tmpSUFFIX`` (a local
    :func:`~stereorisk.io.atomic_path`) and ``.NAME.tmp-PID`` (an upload, :meth:`Store.put`)."""
    wanted: dict[str, list[re.Pattern]] = {}
    for paths in targets.values():
        for rel in paths.values():
            folder, _, name = rel.rpartition("/")
            suffix = PurePosixPath(name).suffix
            pattern = re.compile(rf"^\.{re.escape(name)}\.(.+\.tmp{re.escape(suffix)}|tmp-\d+)$")
            wanted.setdefault(folder, []).append(pattern)
    found = []
    for rel in listing:
        folder, _, name = rel.rpartition("/")
        if name.startswith(".") and any(p.match(name) for p in wanted.get(folder, ())):
            found.append(rel)
    return found


MAX_MANIFEST_NESTING = 16
ECHO_CHARS = 120  # a value from a file, echoed in a message, is cut to this


def _nesting(text: str) -> int:
    """The deepest bracket nesting of a JSON text (brackets inside strings count too: an upper bound)."""
    depth = deepest = 0
    for ch in text:
        if ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def _read_regular(path: Path, limit: int) -> bytes:
    """At most ``limit`` bytes of ``path``, a regular file only: a link to a device (``/dev/zero``) or a
    FIFO (which would block) is a :class:`ClusterError`; the file is opened non-blocking and checked
    after opening, so it cannot be swapped between the check and the read."""
    import stat

    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise ClusterError(f"{path}: cannot be read ({exc.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ClusterError(f"{path}: not a regular file (a device, a FIFO or a folder); not a manifest stereorisk wrote")
        return f.read(limit)


def _echo(value) -> str:
    """``repr(value)`` cut to :data:`ECHO_CHARS`: a file's value in a one-line message."""
    text = repr(value)
    return text if len(text) <= ECHO_CHARS else text[:ECHO_CHARS] + f"... ({len(text):,} characters)"


def _mismatch(old: dict, new: dict) -> str | None:
    for k in new:
        if old.get(k) != new[k]:
            return k
    return None


def run_on_ray(rows: list[dict], job: ClusterJob, *, address: str = "local", actors: int | None = None,
               cpus_per_actor: float = 1.0, resume: bool = False,
               progress: Callable[[int, int], None] | None = None) -> ClusterSummary:
    """Run ``rows`` (:func:`image_rows`, :func:`video_rows`) through an actor pool on Ray.

    ``address``: ``local`` starts a Ray instance on this machine (stopped at the end), ``auto``
    attaches to the cluster this machine belongs to, ``ray://HOST:10001`` to a remote one (an
    already initialised Ray is used as it is). ``actors``: pool size (default: one per GPU where
    the cluster has GPUs, else its CPUs / ``cpus_per_actor``). ``resume``: continue the run whose
    manifest is in ``job.out``. ``progress(finished, total)`` is called as results arrive.
    Raises :class:`ClusterError` for a run that cannot start; failed pairs are in the summary.
    """
    job.out = _absolute(job.out)
    store = Store(job.out)
    identity = job.identity(rows)
    previous = Manifest.read(store)
    manifest = Manifest(store, identity)
    listing = store.listing()
    all_targets = {k: t for r in rows for k, t in _row_targets(r).items()}
    if previous is not None and not resume and not job.force:
        raise ClusterError(f"{store.path(MANIFEST)}: an earlier --ray run's manifest ({len(previous['done'])} of "
                           f"{_echo(previous['job'].get('pairs', '?'))} pairs done); pass --resume to continue it, --force to start over, "
                           "or choose another --out")
    if resume:
        if previous is None:
            raise ClusterError(f"--resume: no manifest in {job.out} ({MANIFEST}); run without --resume to begin")
        differs = _mismatch(previous.get("job", {}), identity)
        if differs:
            raise ClusterError(f"--resume: the run in {job.out} was another job (its {differs} differs: "
                               f"{_echo(previous['job'].get(differs))} then, {_echo(identity[differs])} now); choose another --out")
    elif not job.force:
        existing = [r for t in all_targets.values() for r in t.values() if r in listing]
        if existing:
            raise ClusterError(f"{len(existing)} output file(s) exist already (e.g. {store.path(existing[0])}); "
                               "pass --force to overwrite or choose another --out")
    if resume:  # what a killed run left half-written: its temporary files, never a final name
        for rel in _leftovers(listing, {**all_targets, "": {"manifest": MANIFEST}}):
            store.delete(rel)
    summary = ClusterSummary(total=len(all_targets))
    # complete before the run: every output there (a resumed job wrote them; see the docstring)
    complete = {k for k, t in all_targets.items() if resume and all(r in listing for r in t.values())}
    manifest.done = set(complete)
    summary.skipped = len(complete)
    todo = [r for r in rows if not all(k in complete for k in _row_keys(r))]
    manifest.flush()
    if progress is not None:
        progress(summary.skipped, summary.total)
    if not todo:
        return summary

    ray = require_ray()
    started = False
    if not ray.is_initialized():
        import logging

        # Ray's C++ core logs to the terminal (an auth token note, warnings about its own internals):
        # the run's own lines say what matters
        os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "fatal")
        kwargs: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.ERROR, "log_to_driver": False,
                                  "configure_logging": True}
        try:
            with _quiet_stderr():  # it says that it read the level above, on file descriptor 2
                ray.init(address=address, **kwargs)  # "local": a new instance, even beside a running one
        except Exception as exc:  # noqa: BLE001 - ConnectionError, RuntimeError, ...: one line either way
            raise ClusterError(f"--ray {address}: cannot start or reach Ray ({_one_line(exc)}); "
                               "start a cluster with 'ray start --head' or pass --ray local") from None
        started = True
    try:
        return _run(ray, todo, job, manifest, summary, actors, cpus_per_actor, progress)
    finally:
        if started:
            ray.shutdown()


@contextlib.contextmanager
def _quiet_stderr():
    """File descriptor 2 on /dev/null for the block (native code's log lines), restored after."""
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


@dataclass(frozen=True)
class Pool:
    """The actor pool a run asks Ray for: ``workers`` actors, each with ``remote`` resources, its
    predictor on ``device`` with ``threads`` intra-op threads (None: the runtime's choice)."""

    workers: int
    remote: dict[str, float]
    device: str
    threads: int | None
    describe: str


def plan_pool(resources: dict[str, float], device: str, actors: int | None, cpus_per_actor: float) -> Pool:
    """The pool for a cluster with ``resources`` (``ray.cluster_resources()``: ``CPU``, ``GPU``): one
    actor per GPU where there are GPUs and ``device`` can use them (``auto``, ``cuda``, ``tensorrt``),
    else as many ``cpus_per_actor``-CPU actors as the CPUs hold; ``actors`` caps either (a pool
    larger than the cluster would wait for resources that never come). A :class:`ClusterError`
    for a ``device`` the cluster cannot give or an actor larger than the cluster."""
    gpus = int(resources.get("GPU", 0))
    cpus = float(resources.get("CPU", 0))
    if device in ("cuda", "tensorrt") and gpus == 0:
        raise ClusterError(f"--device {device}: the Ray cluster has no GPUs; pass --device cpu (or auto)")
    if gpus > 0 and device in ("auto", "cuda", "tensorrt"):
        workers = min(actors or gpus, gpus)
        note = f" ({actors} asked, {gpus} GPU(s) in the cluster)" if actors and actors > gpus else ""
        return Pool(workers, {"num_gpus": 1, "num_cpus": min(cpus_per_actor, max(cpus / gpus, 0.1))},
                    "cuda" if device == "auto" else device, None, f"{workers} actor(s), 1 GPU each{note}")
    if cpus_per_actor > cpus:
        raise ClusterError(f"--ray-cpus-per-actor {cpus_per_actor:g}: the cluster has {cpus:g} CPUs; ask for at most that")
    fit = max(1, int(cpus // cpus_per_actor))
    workers = min(actors or fit, fit)
    note = f" ({actors} asked, {fit} fit)" if actors and actors > fit else ""
    return Pool(workers, {"num_cpus": cpus_per_actor}, device, max(1, int(cpus_per_actor)),
                f"{workers} actor(s), {cpus_per_actor:g} CPU(s) each{note}")


def _run(ray, rows: list[dict], job: ClusterJob, manifest: Manifest, summary: ClusterSummary, actors: int | None,
         cpus_per_actor: float, progress) -> ClusterSummary:
    import logging

    from ray.data import DataContext

    logging.getLogger("ray.data").setLevel(logging.ERROR)
    ctx = DataContext.get_current()
    ctx.enable_progress_bars = False  # ours is fed from the results instead
    ctx.print_on_execution_start = False
    pool = plan_pool(ray.cluster_resources(), job.predictor_options.get("device", "auto"), actors, cpus_per_actor)
    workers, remote = pool.workers, pool.remote
    job.predictor_options = {**job.predictor_options, "device": pool.device}
    if job.predictor_options.get("threads") is None and pool.threads is not None:
        job.predictor_options["threads"] = pool.threads  # each actor's runtime uses its own CPUs, not the node's
    summary.workers = workers
    summary.resources = pool.describe
    if job.model is not None and job.model.lower() != "sgbm":
        from stereorisk.runtime.predict import split_model_spec

        job.model_bytes = ray.put(split_model_spec(job.model)[1].read_bytes())
    ds = ray.data.from_items(rows, override_num_blocks=max(1, min(len(rows), 4096)))
    # image pairs in batches of up to 4 per task (an actor then reads the next pair while the model
    # computes, as a local run does), few enough that every actor gets a share of a small folder;
    # a video's row is already a range of frames
    batch = 1 if rows[0]["kind"] != "image" else max(1, min(IMAGE_BATCH, -(-len(rows) // workers)))
    mapped = ds.map_batches(PairActor, fn_constructor_kwargs={"job": job}, batch_size=batch, concurrency=workers,
                            batch_format="default", **remote)
    t0 = time.perf_counter()
    finished = summary.skipped
    manifest.start()
    try:
        for result in mapped.iter_rows():
            key, status = str(result["key"]), str(result["status"])
            finished += 1
            if status == "done":
                if key not in manifest.done:
                    summary.done += 1
                manifest.record(key)
                stat = summary.actors.setdefault(str(result["actor"]), [0, 0.0])
                stat[0] += 1
                stat[1] += float(result["seconds"])
                start, end = (float(t) for t in result["span"])
                summary.span = (min(summary.span[0], start), max(summary.span[1], end))
            elif status == "complete":  # a resumed range's frame whose files were all there
                summary.skipped += 1
                manifest.record(key)
            elif status == "absent":
                summary.absent += 1
            else:
                summary.failed[key] = str(result["reason"])
                manifest.record(key, str(result["reason"]))
            if progress is not None:
                progress(finished, summary.total)
    except Exception as exc:  # noqa: BLE001 - an actor that cannot start (its model), a lost cluster
        raise ClusterError(f"the Ray run stopped: {_cause(exc)}; the manifest keeps what was done (--resume)") from None
    finally:
        summary.wall_s = time.perf_counter() - t0
        manifest.close()
    return summary


def _cause(exc: BaseException) -> str:
    """The first line of the innermost error of a Ray exception chain (a model an actor refused)."""
    while getattr(exc, "cause", None) is not None or exc.__cause__ is not None:
        exc = getattr(exc, "cause", None) or exc.__cause__
    return _one_line(exc)
