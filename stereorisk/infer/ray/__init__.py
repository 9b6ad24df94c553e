"""Batch inference on Ray Data (``stereorisk infer --ray``): the pairs ``infer`` would find become a Ray
dataset, an actor pool of predictors maps them (one actor per GPU where the cluster has GPUs, else
``cpus_per_actor`` CPUs each; the model file read once per actor, with the same checks as a local
run), and each actor writes the same files with the same names as a local run, through the same
:class:`~stereorisk.infer.processing.PairProcessor`.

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
One module per idea, each importing only those before it: ``common`` (the error, the URI test,
the Ray import), ``store`` (local folders and object stores), ``job`` (the job and its rows),
``manifest`` (the resume manifest and the run's summary), ``actor`` (the Ray actor) and ``driver``
(planning and running the pool). May import what :mod:`stereorisk.infer` may.
"""

from __future__ import annotations

from stereorisk.infer.ray.common import IMAGE_BATCH, MANIFEST, MANIFEST_KIND, ClusterError, is_uri, require_ray
from stereorisk.infer.ray.driver import Pool, infer_on_ray, pair_rows, plan_pool, run_on_ray
from stereorisk.infer.ray.job import VIDEO_CHUNK, ClusterJob, bag_rows, image_rows, video_rows
from stereorisk.infer.ray.manifest import ClusterSummary, Manifest
from stereorisk.infer.ray.store import STORE_TIMEOUT_S, Store, fetch, uri_pairs

__all__ = ["IMAGE_BATCH", "MANIFEST", "MANIFEST_KIND", "STORE_TIMEOUT_S", "VIDEO_CHUNK", "ClusterError", "ClusterJob",
           "ClusterSummary", "Manifest", "Pool", "Store", "bag_rows", "fetch", "image_rows", "infer_on_ray", "is_uri", "pair_rows",
           "plan_pool", "require_ray", "run_on_ray", "uri_pairs", "video_rows"]
