"""``infer --ray`` (issue 41) on a local Ray instance of 2 CPUs: the same files as a local ``infer``
(byte for byte: folders, object-store URIs through pyarrow's ``file://`` file system, a video
split into frame ranges), a corrupt pair reported while the rest are written, a run killed
part-way and resumed writing every output once, and a base install without Ray."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from . import fixtures
from .test_bad_inputs import EXE, run_cli
from .test_video import write_videos

FORMATS = "png16,pfm,color"


def _pairs(root: Path, n: int, h: int = 64, w: int = 160, seed: int = 0) -> tuple[Path, Path]:
    rng = np.random.default_rng(seed)
    for i in range(n):
        fixtures.shifted_pair(root / "left" / f"{i:04d}.png", root / "right" / f"{i:04d}.png", rng, h, w, 3 + i % 4)
    return root / "left", root / "right"


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != "infer-manifest.json"}


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "fatal")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
    yield ray
    ray.shutdown()


def test_ray_writes_the_files_a_local_run_writes_and_reports_a_corrupt_pair(local_ray, tmp_path, monkeypatch, capsys):
    left, right = _pairs(tmp_path / "good", 3)
    code, _, err = run_cli(monkeypatch, capsys, "infer", str(left), str(right), "--threads", "1", "--format", FORMATS,
                           "--out", str(tmp_path / "local"))
    assert code == 0, err
    mix = tmp_path / "mix"  # the same pairs and one whose left file is cut short
    _pairs(mix, 3)
    (mix / "left" / "0003.png").write_bytes((left / "0000.png").read_bytes()[:200])
    (mix / "right" / "0003.png").write_bytes((right / "0000.png").read_bytes())
    uri = lambda p: p.resolve().as_uri()  # noqa: E731 - file:///..., read and written through pyarrow.fs
    code, out, err = run_cli(monkeypatch, capsys, "infer", uri(mix / "left"), uri(mix / "right"), "--format", FORMATS,
                             "--out", uri(tmp_path / "ray"), "--ray", "--ray-actors", "2")
    text = " ".join((out + err).split())
    assert code == 1, text
    assert "4 pair(s): 3 done, 0 skipped (complete before this run), 1 failed" in text
    assert "failed: 0003.png:" in text and "Traceback" not in text
    assert "pairs/s overall on 2 actor(s), 1 CPU(s) each" in text and text.count("pairs/s in the model") >= 1
    local, ray = _files(tmp_path / "local"), _files(tmp_path / "ray")
    assert sorted(ray) == sorted(local) and len(local) == 9  # nothing of the corrupt pair, no temporary file
    assert all(ray[name] == local[name] for name in local)  # byte for byte
    manifest = json.loads((tmp_path / "ray" / "infer-manifest.json").read_text())
    assert manifest["done"] == ["0000.png", "0001.png", "0002.png"] and list(manifest["failed"]) == ["0003.png"]

    # a video, split into ranges of 2 frames decoded by different actors, against a sequential local run
    write_videos(tmp_path)
    monkeypatch.setattr("stereorisk.infer.ray.job.VIDEO_CHUNK", 2)
    video = str(tmp_path / "sbs.avi")
    code, _, err = run_cli(monkeypatch, capsys, "infer", video, "--sbs", "--threads", "1", "--format", "png16,pfm",
                           "--out", str(tmp_path / "vlocal"))
    assert code == 0, err
    code, out, err = run_cli(monkeypatch, capsys, "infer", video, "--sbs", "--format", "png16,pfm", "--out",
                             str(tmp_path / "vray"), "--ray")
    assert code == 0, err
    assert "3 pair(s): 3 done" in " ".join(out.split())
    vlocal, vray = _files(tmp_path / "vlocal"), _files(tmp_path / "vray")
    assert sorted(vlocal) == sorted(vray) == [f"sbs/{i:06d}_disp.{e}" for i in range(3) for e in ("pfm", "png")]
    assert all(vray[name] == vlocal[name] for name in vlocal)

    # a ROS 2 bag (issue 55), in ranges of 2 pairs each read from its own stretch of the bag
    try:
        from .test_rosbag import _frames, write_bag
    except pytest.skip.Exception:  # no rosbags here: the image and video parts above still ran
        return
    write_bag(tmp_path / "bag", _frames(5))
    topics = ["--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", "--model", "sgbm",
              "--sgbm-range", "16", "--format", "png16,pfm"]
    code, _, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "bag"), *topics, "--out", str(tmp_path / "blocal"))
    assert code == 0, err
    code, out, err = run_cli(monkeypatch, capsys, "infer", str(tmp_path / "bag"), *topics, "--out", str(tmp_path / "bray"),
                             "--ray", "--ray-actors", "2")
    assert code == 0 and "5 pair(s): 5 done" in " ".join(out.split()), out + err
    blocal, bray = _files(tmp_path / "blocal"), _files(tmp_path / "bray")
    assert sorted(blocal) == sorted(bray) and len(blocal) == 10
    assert all(bray[name] == blocal[name] for name in blocal)


def test_a_killed_run_resumes_and_writes_every_output_once(local_ray, tmp_path, monkeypatch, capsys):
    left, right = _pairs(tmp_path, 8, 192, 384)
    out = tmp_path / "out"
    args = ["infer", str(left), str(right), "--format", "png16,pfm", "--out", str(out), "--ray", "--ray-actors", "1"]
    # a second driver on this test's Ray instance (attached by address, as to a cluster): killing it
    # ends its job and its actors, as a lost driver's would
    address = local_ray.get_runtime_context().gcs_address
    proc = subprocess.Popen([str(EXE), *args[:-3], "--ray", address, "--ray-actors", "1"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    manifest = out / "infer-manifest.json"
    deadline = time.monotonic() + 240
    started: set = set()
    try:  # killed once two pairs have files: before the manifest lists them (it lags by up to 2 s)
        while time.monotonic() < deadline and proc.poll() is None and len(started) < 2:
            started = {p.name.split("_")[0] for p in out.glob("*_disp.*")} if out.is_dir() else set()
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        errors = proc.communicate()[1].decode(errors="replace")
    complete = {k for k in started if all((out / f"{k}_disp.{e}").exists() for e in ("png", "pfm"))}
    assert proc.returncode == -signal.SIGKILL and 2 <= len(started) < 8, f"not stopped part-way: {sorted(started)}\n{errors[-2000:]}"
    before = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.rglob("*_disp.*")}
    # a changed job is refused; so is the folder without --resume
    code, _, err = run_cli(monkeypatch, capsys, *[a if a != "png16,pfm" else "png16" for a in args], "--resume")
    assert code == 1 and "another job (its formats differs" in " ".join(err.split())
    code, _, err = run_cli(monkeypatch, capsys, *args)
    assert code == 1 and "pass --resume to continue it" in " ".join(err.split())
    code, stdout, err = run_cli(monkeypatch, capsys, *args, "--resume")
    assert code == 0, err
    text = " ".join(stdout.split())
    skipped = int(text.split(" skipped")[0].rsplit(" ", 1)[1])
    assert skipped >= len(complete) and f"8 pair(s): {8 - skipped} done, {skipped} skipped" in text
    after = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.rglob("*_disp.*")}
    assert len(after) == 16 and all(after[p] == before[p] for p in before)  # nothing written twice
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]
    assert sorted(json.loads(manifest.read_text())["done"]) == [f"{i:04d}.png" for i in range(8)]


def test_the_library_call_matches_a_local_run(local_ray, tmp_path, monkeypatch, capsys):
    from stereorisk.infer.ray import infer_on_ray

    left, right = _pairs(tmp_path, 3, seed=1)
    code, _, err = run_cli(monkeypatch, capsys, "infer", str(left), str(right), "--model", "sgbm", "--sgbm-range", "16",
                           "--format", "pfm", "--out", str(tmp_path / "local"))
    assert code == 0, err
    summary = infer_on_ray(str(left), str(right), str(tmp_path / "ray"), model="sgbm", formats=("pfm",), max_disp=16.0,
                           device="cpu", actors=1)
    assert (summary.total, summary.done, summary.skipped, summary.failed) == (3, 3, 0, {})
    assert _files(tmp_path / "ray") == _files(tmp_path / "local")
    again = infer_on_ray(str(left), str(right), str(tmp_path / "ray"), model="sgbm", formats=("pfm",), max_disp=16.0,
                         device="cpu", resume=True)
    assert (again.done, again.skipped) == (0, 3)


def test_raw_views_of_a_rig_rectified_by_the_actors_as_by_a_local_run(local_ray, tmp_path, monkeypatch, capsys):
    import cv2

    from stereorisk.camera.rig import write_rig

    from . import rig_views

    rect = rig_views.rectified_rig(rig_views.known_rig())
    write_rig(tmp_path / "rig.yaml", rect)
    *_, raw_l, raw_r = rig_views.raw_plane(rect, 12)
    for side, img in (("left", raw_l), ("right", raw_r)):
        (tmp_path / side).mkdir()
        assert cv2.imwrite(str(tmp_path / side / "0000.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    args = ["infer", str(tmp_path / "left"), str(tmp_path / "right"), "--model", "sgbm", "--sgbm-range", "32",
            "--format", "pfm,depth", "--rectify", str(tmp_path / "rig.yaml")]
    code, _, err = run_cli(monkeypatch, capsys, *args, "--out", str(tmp_path / "local"))
    assert code == 0, err
    code, out, err = run_cli(monkeypatch, capsys, *args, "--out", str(tmp_path / "ray"), "--ray")
    assert code == 0 and "rectified left view's frame" in out, out + err
    local, ray = _files(tmp_path / "local"), _files(tmp_path / "ray")
    assert sorted(local) == sorted(ray) == ["0000_depth.pfm", "0000_depth.png", "0000_disp.pfm", "RECTIFIED.txt"]
    assert all(ray[name] == local[name] for name in local)


def test_the_pool_is_one_actor_per_gpu_or_the_cpus_divided():
    from stereorisk.infer.ray import ClusterError, plan_pool

    gpu = plan_pool({"CPU": 32.0, "GPU": 4.0}, "auto", None, 1.0)
    assert (gpu.workers, gpu.remote, gpu.device, gpu.threads) == (4, {"num_gpus": 1, "num_cpus": 1.0}, "cuda", None)
    assert plan_pool({"CPU": 32.0, "GPU": 4.0}, "auto", 2, 1.0).workers == 2
    capped = plan_pool({"CPU": 32.0, "GPU": 4.0}, "tensorrt", 9, 1.0)
    assert (capped.workers, capped.device) == (4, "tensorrt") and "9 asked, 4 GPU(s)" in capped.describe
    cpu = plan_pool({"CPU": 8.0, "GPU": 4.0}, "cpu", None, 3.0)  # --device cpu leaves the GPUs alone
    assert (cpu.workers, cpu.remote, cpu.device, cpu.threads) == (2, {"num_cpus": 3.0}, "cpu", 3)
    assert plan_pool({"CPU": 2.0}, "auto", 5, 1.0).workers == 2  # more actors than fit would wait forever
    with pytest.raises(ClusterError, match="no GPUs"):
        plan_pool({"CPU": 2.0}, "cuda", None, 1.0)
    with pytest.raises(ClusterError, match="at most that"):
        plan_pool({"CPU": 2.0}, "auto", None, 4.0)


def test_a_manifest_that_is_not_ours_is_refused(tmp_path, monkeypatch, capsys):
    pytest.importorskip("ray")
    left, right = _pairs(tmp_path, 1)
    for text in ("{", '{"kind": "stereorisk infer --ray manifest", "done": [], "job": 5}', "[1]"):
        (tmp_path / "out").mkdir(exist_ok=True)
        (tmp_path / "out" / "infer-manifest.json").write_text(text)
        code, _, err = run_cli(monkeypatch, capsys, "infer", str(left), str(right), "--out", str(tmp_path / "out"), "--ray",
                               "--resume")
        assert code == 1 and "is not a manifest stereorisk wrote" in " ".join(err.split()) and "Traceback" not in err
        assert (tmp_path / "out" / "infer-manifest.json").read_text() == text  # left as it was


def test_the_base_install_has_no_ray(tmp_path):
    import tomllib

    project = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]
    assert not any(d.split("[")[0].strip().startswith("ray") for d in project["dependencies"])
    assert any(d.startswith("ray[data]") for d in project["optional-dependencies"]["ray"])
    left, right = _pairs(tmp_path, 1)
    run = fixtures.run_cli_without("ray", "infer", str(left), str(right), "--out", "o", "--ray", cwd=tmp_path)
    assert run.returncode == 1 and "pip install 'stereorisk[ray]'" in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "o").exists()
    run = fixtures.run_cli_without("ray", "infer", str(left), str(right), "--model", "sgbm", "--out", "o", cwd=tmp_path)
    assert run.returncode == 0, run.stderr  # a local run needs no Ray
