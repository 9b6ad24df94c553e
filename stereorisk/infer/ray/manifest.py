"""The run's resume manifest (``infer-manifest.json``): what the job is, what is complete, what failed; read bounded."""

from __future__ import annotations

import json
import re
import threading
from dataclasses import dataclass, field
from pathlib import PurePosixPath

from stereorisk.infer.ray.common import ClusterError, FLUSH_S, MANIFEST, MANIFEST_KIND
from stereorisk.infer.ray.store import Store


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
            raise ClusterError(f"{store.path(MANIFEST)} is not a manifest stereorisk wrote; choose another `out`")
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




def _echo(value) -> str:
    """``repr(value)`` cut to :data:`ECHO_CHARS`: a file's value in a one-line message."""
    text = repr(value)
    return text if len(text) <= ECHO_CHARS else text[:ECHO_CHARS] + f"... ({len(text):,} characters)"


def _mismatch(old: dict, new: dict) -> str | None:
    for k in new:
        if old.get(k) != new[k]:
            return k
    return None
