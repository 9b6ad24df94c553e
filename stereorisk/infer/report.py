"""What an ``infer`` run did (:class:`InferReport`) and its summary in words (:meth:`InferReport.lines`):
files written, colour scale, density, speed; a Ray run's pairs done / skipped / failed and frames per
second."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from stereorisk.infer.loop import RunStats
from stereorisk.infer.ray.manifest import ClusterSummary
from stereorisk.infer.request import InferRequest

LOW_DENSITY = 5.0  # % of pixels kept by --max-risk below which the summary says how to keep more
FAILED_SHOWN = 10  # failed pairs named one per line; the rest are in the manifest


@dataclass
class InferReport:
    """What a run did: the pairs listed and the frames written (fewer when a video held fewer than
    it declared), the files (``written``: one pair's paths; ``files``: how many), the model's speed
    (ms per frame inside the model) and runtime, the colour scale, ``--max-risk``'s density per pair
    (%) and lowest risk (px), and a Ray run's summary. ``failure``: why the run counts as failed
    (pairs that failed on Ray), else None."""

    request: InferRequest
    listed: int
    stats: RunStats = field(default_factory=RunStats)
    written: list[Path] = field(default_factory=list)
    files: int = 0
    out: str = ""
    provider: str = "?"
    color_max: float | None = None
    densities: list[float] = field(default_factory=list)
    floors: list[float] = field(default_factory=list)
    calibrated: str = "uncalibrated"
    interval: float | None = None
    described: str = ""
    frame_note: Path | None = None
    bag_out: tuple[Path, int] | None = None  # --bag-out: the bag written and its message count
    rerun: tuple[Path | str, int] | None = None  # --rerun: the recording written (or the viewer's URL) and its frames
    ray: ClusterSummary | None = None
    failure: str | None = None

    def lines(self) -> list[tuple[bool, str]]:
        """The run's summary as ``(to_stderr, text)`` lines, in the order they are printed."""
        return _ray_lines(self, self.ray) if self.ray is not None else _local_lines(self)


def _local_lines(r: InferReport) -> list[tuple[bool, str]]:
    """A local run: files, colour scale, density, speed."""
    req, out = r.request, []
    frames = r.stats.frames
    if frames < r.listed:
        out.append((True, f"note: {req.left} declares {r.listed} frames and holds {frames}; all {frames} were written"))
    if req.video is not None:
        out.append((False, f"wrote {req.video} ({frames} frames, colour scale 0-{r.color_max:g} px)"))
    if "color" in req.formats:
        out.append((False, "colour maps: 0-" + (f"{r.color_max:g} px (`color_max`)" if req.color_max is not None else
                                               f"{r.color_max:g} px (the model's range)" if r.color_max is not None else
                                               "P99 px, each frame's 99th-percentile disparity (`color_max` fixes one "
                                               "scale)")))
    out += _frame_note_line(r)
    out += [(False, f"wrote {p}") for p in r.written] if r.written else [(False, f"wrote {r.files} files to {r.out}")]
    if r.bag_out is not None:
        out.append((False, f"wrote {r.bag_out[0]} (ROS 2 bag, MCAP: {r.bag_out[1]} messages on /stereorisk/*)"))
    if r.rerun is not None and isinstance(r.rerun[0], Path):
        out.append((False, f"wrote {r.rerun[0]} (Rerun recording, {r.rerun[1]} frames; open it with: rerun {r.rerun[0]})"))
    elif r.rerun is not None:
        out.append((False, f"streamed {r.rerun[1]} frames to the Rerun viewer at {r.rerun[0]}"))
    out += _density_lines(r)
    if req.quantile is not None:
        out.append((False, f"disparity: the density's {req.quantile:g}-quantile (not its median)"))
    if r.interval is not None:
        out.append((False, f"interval: the density's central {r.interval:g} (quantiles {0.5 * (1 - r.interval):g}"
                           f"-{0.5 * (1 + r.interval):g}), raw"))
    out.append((False, f"{frames} frame(s), {r.stats.ms_per_frame:.0f} ms/frame, {r.provider}"))
    if r.described:  # SGBM: the range it searched
        out.append((False, r.described))
    return out


def _frame_note_line(r: InferReport) -> list[tuple[bool, str]]:
    """--rectify: which frame the maps are in, and the note written beside them."""
    if r.frame_note is None:
        return []
    return [(False, f"the maps are in the rectified left view's frame ({r.request.rectify}: R1, P1), not the raw "
                    f"image's; wrote {r.frame_note}")]


def _density_lines(r: InferReport) -> list[tuple[bool, str]]:
    """--max-risk: the share of pixels kept, and how to keep more when it is very low."""
    if not r.densities:
        return []
    max_risk, mean = r.request.max_risk, sum(r.densities) / len(r.densities)
    out = [(False, f"density {mean:.1f} % (pixels with risk <= {max_risk:g} px, {r.calibrated} risk)"
                   + (f"; per pair {min(r.densities):.1f}-{max(r.densities):.1f} %" if len(r.densities) > 1 else ""))]
    if mean < LOW_DENSITY:
        out.append((True, f"warning: `max_risk` {max_risk:g} keeps {mean:.1f} % of the pixels; this model's risk is at "
                          f"least {min(r.floors):.2f} px here: pass a larger `max_risk`"
                          + ("" if r.calibrated.startswith("calibrated (") else
                             ", or a model calibrated with 'stereorisk export --risk --calibrate-risk 64'")))
    return out


def _ray_lines(r: InferReport, s: ClusterSummary) -> list[tuple[bool, str]]:
    """A Ray run: pairs done / skipped / failed, throughput overall and per actor, the manifest."""
    from stereorisk.infer.ray import MANIFEST, Store

    out = [(False, f"{s.total} pair(s): {s.done} done, {s.skipped} skipped (complete before this run), {len(s.failed)} "
                   "failed" + (f", {s.absent} frame(s) the video declared and did not hold" if s.absent else ""))]
    if s.done:
        out.append((False, f"{s.fps:.2f} pairs/s overall on {s.resources} ({s.wall_s:.1f} s"
                           + (f"; {s.steady_fps:.2f} pairs/s from the first pair's compute to the last write)"
                              if s.steady_fps else ")")))
        out += [(False, f"  actor {name}: {n} pair(s), {n / seconds if seconds > 0 else 0:.2f} pairs/s in the model")
                for name, (n, seconds) in sorted(s.actors.items()) if n]
    out.append((False, f"outputs in {r.request.out}; manifest {Store(r.request.out).path(MANIFEST)}"))
    out += _frame_note_line(r)
    out += [(True, f"failed: {key}: {reason}") for key, reason in list(s.failed.items())[:FAILED_SHOWN]]
    return out
