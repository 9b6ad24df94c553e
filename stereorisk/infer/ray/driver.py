"""The driver: the rows of a run, the pool it plans, the run itself and its summary."""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable

from stereorisk.errors import one_line
from stereorisk.pairs import PairError
from stereorisk.infer.processing import InferSettings
from stereorisk.infer.ray.common import ClusterError, IMAGE_BATCH, MANIFEST, is_uri, require_ray
from stereorisk.infer.ray.store import Store, uri_pairs
from stereorisk.infer.ray.job import ClusterJob, _absolute, _row_keys, _row_targets, image_rows
from stereorisk.infer.ray.manifest import ClusterSummary, Manifest, _echo, _leftovers, _mismatch
from stereorisk.infer.ray.actor import PairActor
from stereorisk.runtime.options import PredictorOptions


def pair_rows(left: str, right: str, formats: Iterable[str]) -> list[dict]:
    """Dataset rows of the image pairs ``infer`` finds for ``left`` / ``right``: local files,
    folders or globs (:func:`~stereorisk.pairs.find_pairs`) or two file / folder URIs
    (:func:`uri_pairs`). Raises :class:`~stereorisk.pairs.PairError`."""
    from stereorisk.pairs import find_pairs

    if is_uri(left) != is_uri(right):
        raise PairError(f"{left if is_uri(left) else right} is a URI and the other side is not; pass two URIs or two paths")
    return image_rows(uri_pairs(left, right) if is_uri(left) else find_pairs(left, right), formats)


def infer_on_ray(left: str, right: str, out: str, *, model: str | None = None, formats: Iterable[str] = ("png16",),
                 address: str = "local", actors: int | None = None, cpus_per_actor: float = 1.0, resume: bool = False,
                 force: bool = False, settings: dict[str, Any] | None = None, **predictor_options: Any) -> ClusterSummary:
    """The library call of ``stereorisk infer LEFT RIGHT --ray``: every image pair of ``left`` /
    ``right`` (see :func:`pair_rows`) through an actor pool, the maps written to ``out`` (a folder
    or URI) with a local run's names. ``model``: as ``infer --model`` (None: the shipped one);
    ``settings``: :class:`~stereorisk.infer.processing.InferSettings` fields besides ``formats``;
    ``predictor_options``: :meth:`~stereorisk.runtime.predict.Predictor.from_path`'s (``device``,
    ``precision``, ``risk``, ...). See :func:`run_on_ray` for the rest."""
    formats = tuple(formats)
    predictor_options.setdefault("risk", "risk" in formats or (settings or {}).get("max_risk") is not None)
    if "interval" in formats:
        predictor_options.setdefault("interval", "auto")
    rows = pair_rows(str(left), str(right), formats)
    options = PredictorOptions(**{"device": "auto", **predictor_options})
    job = ClusterJob(model, options, InferSettings(formats, **(settings or {})), str(out), force)
    return run_on_ray(rows, job, address=address, actors=actors, cpus_per_actor=cpus_per_actor, resume=resume)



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
        raise ClusterError(f"{store.path(MANIFEST)}: an earlier `ray` run's manifest ({len(previous['done'])} of "
                           f"{_echo(previous['job'].get('pairs', '?'))} pairs done); pass `resume` to continue it, `force` to start over, "
                           "or choose another `out`")
    if resume:
        if previous is None:
            raise ClusterError(f"`resume`: no manifest in {job.out} ({MANIFEST}); run without `resume` to begin")
        differs = _mismatch(previous.get("job", {}), identity)
        if differs:
            raise ClusterError(f"`resume`: the run in {job.out} was another job (its {differs} differs: "
                               f"{_echo(previous['job'].get(differs))} then, {_echo(identity[differs])} now); choose another `out`")
    elif not job.force:
        existing = [r for t in all_targets.values() for r in t.values() if r in listing]
        if existing:
            raise ClusterError(f"{len(existing)} output file(s) exist already (e.g. {store.path(existing[0])}); "
                               "pass `force` to overwrite or choose another `out`")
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
            raise ClusterError(f"`ray` {address}: cannot start or reach Ray ({one_line(exc)}); "
                               "start a cluster with 'ray start --head' or pass `ray` local") from None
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
        raise ClusterError(f"`device` {device}: the Ray cluster has no GPUs; pass `device` cpu (or auto)")
    if gpus > 0 and device in ("auto", "cuda", "tensorrt"):
        workers = min(actors or gpus, gpus)
        note = f" ({actors} asked, {gpus} GPU(s) in the cluster)" if actors and actors > gpus else ""
        return Pool(workers, {"num_gpus": 1, "num_cpus": min(cpus_per_actor, max(cpus / gpus, 0.1))},
                    "cuda" if device == "auto" else device, None, f"{workers} actor(s), 1 GPU each{note}")
    if cpus_per_actor > cpus:
        raise ClusterError(f"`ray_cpus_per_actor` {cpus_per_actor:g}: the cluster has {cpus:g} CPUs; ask for at most that")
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
    pool = plan_pool(ray.cluster_resources(), job.options.device, actors, cpus_per_actor)
    workers, remote = pool.workers, pool.remote
    # each actor's runtime uses its own CPUs, not the node's
    job.options = job.options.with_(device=pool.device, threads=job.options.threads if job.options.threads is not None
                                    else pool.threads)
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
        raise ClusterError(f"the Ray run stopped: {_cause(exc)}; the manifest keeps what was done (`resume`)") from None
    finally:
        summary.wall_s = time.perf_counter() - t0
        manifest.close()
    return summary


def _cause(exc: BaseException) -> str:
    """The first line of the innermost error of a Ray exception chain (a model an actor refused)."""
    while getattr(exc, "cause", None) is not None or exc.__cause__ is not None:
        exc = getattr(exc, "cause", None) or exc.__cause__
    return one_line(exc)
