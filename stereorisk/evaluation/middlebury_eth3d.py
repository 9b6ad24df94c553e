"""Middlebury v3 and ETH3D two-view submissions: the upload layouts, writing them, and checking a zip
made by any tool as those servers read it (:func:`validate_zip`). KITTI's are in :mod:`.submit`.

Layouts (from the benchmarks' own instructions):

- **Middlebury v3** (vision.middlebury.edu/stereo/submit3/upload-format.html, and the MiddEval3 SDK's
  ``makezip``): one resolution X of F, H or Q; for every scene of ``trainingX/`` and ``testX/``
  (15 each), ``trainingX/<scene>/disp0ALG.pfm`` (dense: no invalid value) and/or
  ``disp0ALG_s.pfm`` (sparse: +inf = no disparity), and ``timeALG.txt``: the seconds for that
  scene, that number only (measured on the dense result where both are given). PFM: float32
  grayscale, rows bottom to top, the left image's size at that resolution. Test results need the
  training results beside them; training results alone are what the online training evaluation takes.
- **ETH3D two-view (low-res)** (eth3d.net, as the public submission scripts write it):
  ``low_res_two_view/<scene>.pfm`` for the 27 training and 20 test scenes, float32 grayscale PFM
  of the left image's size (+inf allowed: it lowers the coverage), and ``<scene>.txt`` holding
  ``runtime <seconds>``.
"""

from __future__ import annotations

import collections
import math
import re
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.evaluation.kitti import Finding, SubmissionError, open_zip
from stereorisk.io import checked_file, image_size
from stereorisk.errors import one_line

MIDDLEBURY_TRAINING = ("Adirondack", "ArtL", "Jadeplant", "Motorcycle", "MotorcycleE", "Piano", "PianoL", "Pipes",
                       "Playroom", "Playtable", "PlaytableP", "Recycle", "Shelves", "Teddy", "Vintage")
MIDDLEBURY_TEST = ("Australia", "AustraliaP", "Bicycle2", "Classroom2", "Classroom2E", "Computer", "Crusade", "CrusadeP",
                   "Djembe", "DjembeL", "Hoops", "Livingroom", "Newkuba", "Plants", "Staircase")
# The v3 table's weights (percent): the older scenes (Teddy, Art, Computer) and the variants of
# another scene (E: exposure, L: lighting, P: perfect rectification) count half.
_HALF = {"ArtL", "MotorcycleE", "PianoL", "PlaytableP", "Teddy", "AustraliaP", "Classroom2E", "Computer", "CrusadeP", "DjembeL"}
MIDDLEBURY_WEIGHTS = {s: 4.0 if s in _HALF else 8.0 for s in MIDDLEBURY_TRAINING + MIDDLEBURY_TEST}
ETH3D_TRAINING = tuple(f"delivery_area_{i}{v}" for i in (1, 2, 3) for v in "ls") + tuple(
    f"electro_{i}{v}" for i in (1, 2, 3) for v in "ls") + ("facade_1s", "forest_1s", "forest_2s") + tuple(
    f"playground_{i}{v}" for i in (1, 2, 3) for v in "ls") + ("terrace_1s", "terrace_2s") + tuple(
    f"terrains_{i}{v}" for i in (1, 2) for v in "ls")
ETH3D_TEST = ("lakeside_1l", "lakeside_1s", "sand_box_1l", "sand_box_1s") + tuple(
    f"storage_room_{i}{v}" for i in ("1", "2", "2_1", "2_2", "3") for v in "ls") + tuple(
    f"tunnel_{i}{v}" for i in (1, 2, 3) for v in "ls")
RESOLUTIONS = ("F", "H", "Q")
ALG_NAME = re.compile(r"[A-Za-z][A-Za-z0-9]{0,19}")  # the SDK's ALG: a short name, letters and digits

MAX_ZIP_BYTES = 4 << 30  # a Middlebury F submission, dense and sparse, is ~1.5 GB
MAX_MEMBER_BYTES = 128 << 20  # one F map (~3000x2000 float32) is ~24 MB
MAX_INFLATED_BYTES = 8 << 30
MAX_MAP_PIXELS = 4096 * 4096
MAX_TIME_BYTES = 256


@dataclass(frozen=True)
class Scene:
    """One pair of a submission: its ``split`` (training / test), ``name`` and the left/right images."""

    split: str
    name: str
    left: Path
    right: Path


def _scenes(root: Path, folders: dict[str, str], what: str) -> list[Scene]:
    """Every scene folder (sorted) of ``ROOT/folders[split]`` with ``im0.png`` / ``im1.png``; a
    :class:`SubmissionError` naming the first folder missing or incomplete (``what``: where from)."""
    out = []
    for split, folder in folders.items():
        base = root / folder
        if not base.is_dir():
            raise SubmissionError(f"{root}: no {folder}/ folder; pass the root holding {' and '.join(f + '/' for f in folders.values())} "
                                  f"({what})")
        for d in sorted(p for p in base.iterdir() if p.is_dir()):
            for f in ("im0.png", "im1.png"):
                if not (d / f).is_file():
                    raise SubmissionError(f"{d}: no {f}; restore the scene ({what})")
            out.append(Scene(split, d.name, d / "im0.png", d / "im1.png"))
    return out


def middlebury_scenes(root: Path, resolution: str, splits: tuple[str, ...] = ("training", "test")) -> list[Scene]:
    """The scenes of ``ROOT/training<R>/`` and ``ROOT/test<R>/`` (``splits``)."""
    return _scenes(root, {s: f"{s}{resolution}" for s in splits}, f"MiddEval3-data-{resolution}.zip")


def eth3d_scenes(root: Path) -> list[Scene]:
    """The scenes of ``ROOT/two_view_training/`` and ``ROOT/two_view_test/``."""
    return _scenes(root, {s: f"two_view_{s}" for s in ("training", "test")}, "ETH3D's two_view_training.7z, two_view_test.7z")


def check_official(scenes: list[Scene], training: tuple[str, ...], test: tuple[str, ...], what: str) -> None:
    """A :class:`SubmissionError` unless ``scenes`` are exactly the benchmark's (the server takes no other set)."""
    have = {(s.split, s.name) for s in scenes}
    want = {("training", n) for n in training} | {("test", n) for n in test}
    missing, extra = sorted(want - have), sorted(have - want)
    if missing or extra:
        parts = ([f"{len(missing)} of its {len(want)} scenes missing (e.g. {', '.join(f'{a}/{b}' for a, b in missing[:3])})"]
                 if missing else []) + ([f"{len(extra)} not its own (e.g. {', '.join(f'{a}/{b}' for a, b in extra[:3])})"]
                                        if extra else [])
        raise SubmissionError(f"not the {what} scene set: {'; '.join(parts)}; restore the dataset, or pass `limit` N for "
                              "a dry run")


def middlebury_members(resolution: str, scene: Scene, alg: str) -> dict[str, str]:
    """Zip member names of one scene: ``dense``, ``sparse`` and ``time``."""
    base = f"{scene.split}{resolution}/{scene.name}"
    return {"dense": f"{base}/disp0{alg}.pfm", "sparse": f"{base}/disp0{alg}_s.pfm", "time": f"{base}/time{alg}.txt"}


def eth3d_members(scene: Scene) -> dict[str, str]:
    return {"dense": f"low_res_two_view/{scene.name}.pfm", "time": f"low_res_two_view/{scene.name}.txt"}


def encode_pfm(disp: np.ndarray) -> bytes:
    """A float32 grayscale PFM of ``disp`` ``[H,W]`` (px; +inf kept): OpenCV's encoder, little-endian
    (negative scale), rows bottom to top."""
    import cv2

    ok, buf = cv2.imencode(".pfm", np.ascontiguousarray(disp, np.float32))
    if not ok:
        raise OSError("could not encode a PFM")
    return buf.tobytes()


def parse_pfm(raw: bytes) -> np.ndarray:
    """Decode a PFM as the servers read one (``[H,W]`` float32, top row first), or a StereoRiskError that
    says what is wrong: not ``Pf`` (grayscale), a malformed header, or fewer bytes than it declares.
    Written from the format's definition (netpbm), not with OpenCV: it checks what a reader may forgive."""
    fields, pos = [], 0
    for _ in range(3):  # "Pf", "W H", scale: each ends at a newline (comments are not part of PFM)
        end = raw.find(b"\n", pos, pos + 64)
        if end < 0:
            raise StereoRiskError("not a PFM header (Pf / width height / scale lines)")
        fields.append(raw[pos:end].decode("ascii", "replace").strip())
        pos = end + 1
    if fields[0] != "Pf":
        raise StereoRiskError("a colour PFM (PF)" if fields[0] == "PF" else "not a PFM file")
    try:
        w, h = (int(v) for v in fields[1].split())
        scale = float(fields[2])
    except ValueError:
        raise StereoRiskError(f"a malformed PFM header ({fields[1]!r}, {fields[2]!r})") from None
    if not (0 < w and 0 < h and w * h <= MAX_MAP_PIXELS) or scale == 0 or not math.isfinite(scale):
        raise StereoRiskError(f"a PFM header declaring {w}x{h} px, scale {scale:g}")
    if len(raw) - pos < 4 * w * h:
        raise StereoRiskError(f"a PFM with {len(raw) - pos} data bytes, fewer than its {w}x{h} px need")
    data = np.frombuffer(raw, "<f4" if scale < 0 else ">f4", count=w * h, offset=pos).reshape(h, w)
    return np.ascontiguousarray(data[::-1], np.float32)


def parse_time(text: str, benchmark: str) -> float:
    """The seconds of one timing file: Middlebury's holds the number only, ETH3D's ``runtime <s>``."""
    words = text.split()
    if benchmark == "eth3d":
        if len(words) != 2 or words[0] != "runtime":
            raise StereoRiskError("not 'runtime <seconds>'")
        words = words[1:]
    if len(words) != 1:
        raise StereoRiskError("not one number")
    t = float(words[0])
    if not (math.isfinite(t) and t > 0):
        raise StereoRiskError(f"{t:g} s is not a positive time")
    return t


def format_time(seconds: float, benchmark: str) -> str:
    return f"runtime {seconds:.4f}\n" if benchmark == "eth3d" else f"{seconds:.4f}\n"


class LeaderboardZip:
    """One PFM (dense; and the sparse one for Middlebury with ``--max-risk``) and one timing file per
    scene into an open zip (the caller makes the file atomic). PFMs compress ~2x: deflated."""

    def __init__(self, benchmark: str, path: Path, resolution: str = "Q", alg: str = "") -> None:
        self.benchmark, self.resolution, self.alg = benchmark, resolution, alg
        self.zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1)

    def members(self, scene: Scene) -> dict[str, str]:
        return middlebury_members(self.resolution, scene, self.alg) if self.benchmark == "middlebury" else eth3d_members(scene)

    def add(self, scene: Scene, disp: np.ndarray, seconds: float, sparse: np.ndarray | None = None) -> None:
        """``disp`` the dense map ``[H,W]`` (px at the scene's resolution; must be finite), ``sparse``
        with +inf where it has no disparity, ``seconds`` the model's time on the scene."""
        if not np.isfinite(disp).all():
            raise StereoRiskError(f"{scene.split}/{scene.name}: the model returned non-finite disparities; a dense result "
                                  "must be finite (the server rejects it)")
        names = self.members(scene)
        if self.benchmark == "eth3d" and sparse is not None:
            disp = sparse  # ETH3D has one map per scene: its invalid pixels lower the coverage
        self.zip.writestr(names["dense"], encode_pfm(disp))
        if sparse is not None and "sparse" in names:
            self.zip.writestr(names["sparse"], encode_pfm(sparse))
        self.zip.writestr(names["time"], format_time(seconds, self.benchmark))

    def close(self) -> None:
        self.zip.close()


# --- checking a zip made by any tool -----------------------------------------------------------------


def _expected(benchmark: str, data: Path | None, resolution: str | None) -> tuple[list[Scene], str]:
    """The scenes a zip must hold (the tree's with ``data``, else the official lists) and their source."""
    if data is not None:
        scenes = middlebury_scenes(data, resolution) if benchmark == "middlebury" else eth3d_scenes(data)
        return scenes, f"the scenes of {data}"
    lists = (MIDDLEBURY_TRAINING, MIDDLEBURY_TEST) if benchmark == "middlebury" else (ETH3D_TRAINING, ETH3D_TEST)
    return ([Scene(split, n, Path(), Path()) for split, names in zip(("training", "test"), lists) for n in names],
            "the benchmark's official scene list")


def _resolution_and_alg(names: list[str]) -> tuple[str | None, str | None, list[str]]:
    """Middlebury: the one resolution and ALG name the zip's maps use, and what disagrees."""
    found = collections.Counter()
    for n in names:
        m = re.fullmatch(r"(training|test)([FHQ])/[^/]+/disp0([A-Za-z0-9]+?)(_s)?\.pfm", n)
        if m:
            found[(m.group(2), m.group(3))] += 1
    if not found:
        return None, None, []
    (res, alg), _ = found.most_common(1)[0]
    return res, alg, [f"{r}/{a}" for (r, a) in found if (r, a) != (res, alg)]


def _orientation(disp: np.ndarray, gt: np.ndarray) -> str | None:
    """A reason when ``disp`` matches the ground truth far better upside down (rows written top first)."""
    ok = np.isfinite(gt) & np.isfinite(disp) & np.isfinite(disp[::-1])
    if ok.sum() < 16:
        return None
    straight, flipped = np.abs(disp - gt)[ok].mean(), np.abs(disp[::-1] - gt)[ok].mean()
    return f"upside down (mean error {straight:.1f} px, {flipped:.1f} flipped)" if flipped < 0.5 * straight and straight > 1 else None


def validate_zip(benchmark: str, path: Path, data: Path | None = None) -> list[Finding]:
    """Check a Middlebury v3 or ETH3D two-view submission zip as the server reads it: every scene
    present once (of ``data``'s tree, else the official lists), one resolution and algorithm name
    (Middlebury), float32 grayscale PFMs that decode, finite values or +inf only (a Middlebury dense
    map: finite only), each of its left image's size and the right way up (with ``data``: sizes from
    the images' headers, orientation against the training ground truth), and well-formed timing files;
    nothing else in the zip. Returns every :class:`~stereorisk.evaluation.kitti.Finding`."""
    what = "Middlebury v3" if benchmark == "middlebury" else "ETH3D two-view"
    path = checked_file(path, MAX_ZIP_BYTES, SubmissionError, "zip file", f"any {what} submission")
    archive = open_zip(path, MAX_LEADERBOARD_ENTRIES, what)
    findings: list[Finding] = []
    with archive:
        infos = [i for i in archive.infolist() if not i.is_dir()]
        names = [i.filename for i in infos]
        resolution = alg = None
        if benchmark == "middlebury":
            resolution, alg, other = _resolution_and_alg(names)
            if resolution is None:
                raise SubmissionError(f"{path}: no trainingX/<scene>/disp0ALG.pfm in it (X = F, H or Q); not a "
                                      "Middlebury v3 submission")
            findings.append(Finding("resolution and name", not other, f"{resolution}, algorithm {alg}" + (
                f"; also {', '.join(other[:3])}: one resolution and one name per upload" if other else "")))
        expected, source = _expected(benchmark, data, resolution)
        if sum(i.file_size for i in infos) > MAX_INFLATED_BYTES:
            raise SubmissionError(f"{path}: inflates to more than {MAX_INFLATED_BYTES >> 30} GiB (declared); no {what} "
                                  "submission is that large")
        counts = collections.Counter(names)
        members = {s: middlebury_members(resolution, s, alg) if benchmark == "middlebury" else eth3d_members(s)
                   for s in expected}
        layout = {v for m in members.values() for v in m.values()}
        present = set(names)
        if benchmark == "middlebury":
            missing = [f"{s.split}/{s.name}" for s, m in members.items() if m["dense"] not in present and m["sparse"] not in present]
            training = [s for s in expected if s.split == "training"]
            if all(s.split == "test" or (members[s]["dense"] not in present and members[s]["sparse"] not in present)
                   for s in training) and any(members[s]["dense"] in present for s in expected if s.split == "test"):
                findings.append(Finding("training results", False, "test results without the training results; "
                                        "upload both (the SDK's makezip does)"))
        else:
            missing = [s.name for s, m in members.items() if m["dense"] not in present]
        findings.append(Finding("scenes", not missing, f"{len(expected) - len(missing)} of {len(expected)} ({source})" + (
            f"; missing {len(missing)} (e.g. {', '.join(missing[:3])})" if missing else "")))
        no_time = [f"{s.split}/{s.name}" for s, m in members.items() if m["time"] not in present
                   and any(m.get(k) in present for k in ("dense", "sparse"))]
        extra = [n for n in names if n not in layout]
        hint = ""
        if extra and any(n.endswith(tuple(v.split("/", 1)[-1] for v in layout)) for n in extra):
            hint = "; the zip's root must hold " + ("training" + (resolution or "X") + "/ and test" + (resolution or "X") + "/"
                                                  if benchmark == "middlebury" else "low_res_two_view/") + ", not another folder"
        findings.append(Finding("other files", not extra, "none" if not extra else f"{len(extra)} not in the layout (e.g. "
                                f"{', '.join(extra[:3])}){hint}"))
        dupes = sorted(n for n, c in counts.items() if c > 1)
        if dupes:
            findings.append(Finding("duplicates", False, f"{len(dupes)} names twice (e.g. {dupes[0]})"))
        findings += _content_findings(benchmark, data, _member_problems(archive, benchmark, resolution, data, members,
                                                                        present), no_time)
    return findings


def _member_problems(archive: zipfile.ZipFile, benchmark: str, resolution: str | None, data: Path | None,
                     members: dict, present: set[str]) -> tuple[list[str], ...]:
    """Each scene's maps and timing file as the server reads them: ``(unreadable PFMs, values it
    rejects, sizes that differ from the left image, maps upside down, malformed timing files)``."""
    bad_pfm, bad_values, bad_size, upside, bad_time = [], [], [], [], []
    for s, m in members.items():
        size = None
        if data is not None:
            with open(s.left, "rb") as f:
                size = image_size(f.read(64 * 1024))
        gt = _training_gt(data, benchmark, resolution, s) if data is not None and s.split == "training" else None
        for kind in ("dense", "sparse"):
            name = m.get(kind)
            if name not in present:
                continue
            info = archive.getinfo(name)
            if info.file_size > MAX_MEMBER_BYTES:
                bad_pfm.append(f"{name} ({info.file_size >> 20} MiB)")
                continue
            try:
                disp = parse_pfm(archive.read(info))
            except (zipfile.BadZipFile, zlib.error, RuntimeError, NotImplementedError, EOFError, OSError) as exc:
                bad_pfm.append(f"{name} (unreadable member: {one_line(exc, 60)})")
                continue
            except ValueError as exc:
                bad_pfm.append(f"{name} ({exc})")
                continue
            wrong = np.isnan(disp) | np.isneginf(disp) | (np.isposinf(disp) & (benchmark == "middlebury" and kind == "dense"))
            if wrong.any():
                kinds = [k for k, v in (("NaN", np.isnan(disp)), ("-inf", np.isneginf(disp)),
                                        ("+inf in a dense map", np.isposinf(disp) & wrong)) if v.any()]
                bad_values.append(f"{name} ({int(wrong.sum())} px: {', '.join(kinds)})")
            if size is not None and (disp.shape[1], disp.shape[0]) != tuple(size):
                bad_size.append(f"{name} ({disp.shape[1]}x{disp.shape[0]}, its image {size[0]}x{size[1]})")
            elif gt is not None and gt.shape == disp.shape:
                why = _orientation(disp, gt)
                if why:
                    upside.append(f"{name} {why}")
        if m["time"] in present:
            info = archive.getinfo(m["time"])
            try:
                if info.file_size > MAX_TIME_BYTES:
                    raise StereoRiskError(f"{info.file_size} bytes")
                parse_time(archive.read(info).decode("ascii"), benchmark)
            except (ValueError, UnicodeDecodeError, zipfile.BadZipFile, zlib.error, OSError) as exc:
                bad_time.append(f"{m['time']} ({one_line(exc, 60)})")
    return bad_pfm, bad_values, bad_size, upside, bad_time


def _content_findings(benchmark: str, data: Path | None, problems: tuple[list[str], ...],
                      no_time: list[str]) -> list[Finding]:
    """The findings of :func:`_member_problems`' lists (and the scenes without a timing file)."""
    bad_pfm, bad_values, bad_size, upside, bad_time = problems
    findings: list[Finding] = []
    findings.append(Finding("float32 PFMs", not bad_pfm, "all" if not bad_pfm else f"{len(bad_pfm)} not (e.g. "
                            f"{'; '.join(bad_pfm[:2])}); write a grayscale 'Pf' PFM"))
    findings.append(Finding("values", not bad_values, ("finite (dense) or +inf (sparse)" if benchmark == "middlebury"
                                                       else "finite or +inf") if not bad_values else
                            f"{len(bad_values)} maps hold what the server rejects (e.g. {'; '.join(bad_values[:2])})"))
    if data is not None:
        findings.append(Finding("image sizes", not bad_size, f"all match {data}" if not bad_size else
                                f"{len(bad_size)} differ (e.g. {'; '.join(bad_size[:2])}); predict at the left image's size"))
        findings.append(Finding("orientation", not upside, "checked against the training ground truth" if not upside else
                                f"{len(upside)} maps (e.g. {upside[0]}); PFM stores the bottom row first"))
    else:
        findings.append(Finding("image sizes", True, "not checked (pass `data` ROOT)", warning=True))
    findings.append(Finding("timing files", not (bad_time or no_time), "all" if not (bad_time or no_time) else
                            "; ".join(([f"{len(no_time)} scenes without one (e.g. {no_time[0]})"] if no_time else [])
                                      + ([f"{len(bad_time)} malformed (e.g. {bad_time[0]})"] if bad_time else []))
                            + ("" if not (bad_time or no_time) else
                               "; write the seconds alone" if benchmark == "middlebury" else "; write 'runtime <seconds>'")))
    return findings


MAX_LEADERBOARD_ENTRIES = 10_000  # a Middlebury or ETH3D submission holds ~100


def _training_gt(root: Path, benchmark: str, resolution: str | None, scene: Scene) -> np.ndarray | None:
    """The training ground truth of ``scene`` at the submission's resolution, where the tree has it;
    read with :func:`parse_pfm` (our own decoder: no OpenCV log lines) at most :data:`MAX_MEMBER_BYTES`,
    and an unreadable or truncated file is a one-line :class:`SubmissionError` naming it."""
    p = (root / f"training{resolution}" / scene.name / "disp0GT.pfm" if benchmark == "middlebury"
         else root / "two_view_training_gt" / scene.name / "disp0GT.pfm")
    if not p.is_file():
        return None
    try:
        with open(p, "rb") as f:
            raw = f.read(MAX_MEMBER_BYTES + 1)
        if len(raw) > MAX_MEMBER_BYTES:
            raise StereoRiskError(f"larger than {MAX_MEMBER_BYTES >> 20} MiB")
        gt = parse_pfm(raw)
    except (OSError, ValueError) as exc:
        raise SubmissionError(f"{p}: the training ground truth cannot be read ({exc}); fix or remove it, or validate "
                              "without `data`") from None
    return np.where(np.isfinite(gt), gt, np.nan)
