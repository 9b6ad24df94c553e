"""Where a run's files are: a local folder or an object-store prefix (pyarrow), each request bounded in time."""

from __future__ import annotations

import os
import shutil
import threading
from pathlib import Path, PurePosixPath
from typing import Any, Callable

from stereorisk.pairs import IMAGE_SUFFIXES, PairError
from stereorisk.io import MAX_FILE_BYTES, atomic_path
from stereorisk.errors import one_line
from stereorisk.infer.ray.common import ClusterError, _read_regular, is_uri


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
    as :func:`~stereorisk.pairs.find_pairs` matches local folders)."""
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
