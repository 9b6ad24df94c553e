"""ROS 2 bags in (issue 55, point 1): bags written here with ``rosbags`` (both storages, mono and
colour, a compressed topic, a dropped frame, a pair out of tolerance) give the maps ``infer`` makes
from the same frames as PNG files, byte for byte; depth comes from the bag's CameraInfo; hostile
bags are one line, nothing written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

rosbags = pytest.importorskip("rosbags")

from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from stereorisk.io import read_pfm  # noqa: E402

EXE = Path(sys.executable).with_name("stereorisk")
TS = get_typestore(Stores.ROS2_HUMBLE)
Image, CompressedImage, CameraInfo = (TS.types[f"sensor_msgs/msg/{n}"] for n in ("Image", "CompressedImage", "CameraInfo"))
Header, Time = TS.types["std_msgs/msg/Header"], TS.types["builtin_interfaces/msg/Time"]
RoI = TS.types["sensor_msgs/msg/RegionOfInterest"]
T0 = 1_700_000_000 * 10**9
H, W, F, B = 48, 96, 60.0, 0.12  # px, px, px, m


def _frames(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` textured RGB pairs, the right view shifted by 3 px (a fronto-parallel scene)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        base = cv2.resize((rng.random((H // 4, (W + 8) // 4, 3)) * 255).astype(np.uint8), (W + 8, H),
                          interpolation=cv2.INTER_CUBIC)
        out.append((np.ascontiguousarray(base[:, 8:]), np.ascontiguousarray(base[:, 5:W + 5])))
    return out


def _header(t: int, frame: str = "cam_left"):
    return Header(Time(t // 10**9, t % 10**9), frame)


def _image(img: np.ndarray, t: int, encoding: str):
    if encoding == "mono8":
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    elif encoding == "bgr8":
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    channels = 1 if img.ndim == 2 else 3
    h, w = img.shape[:2]
    return Image(_header(t), h, w, encoding, 0, w * channels, img.reshape(-1).copy())


def _compressed(img: np.ndarray, t: int):
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return CompressedImage(_header(t), "png", np.frombuffer(png.tobytes(), np.uint8).copy())


def _info(t: int, tx: float):
    p = np.array([F, 0, W / 2, tx, 0, F, H / 2, 0, 0, 0, 1, 0], np.float64)
    return CameraInfo(_header(t), H, W, "plumb_bob", np.zeros(5), np.eye(3).ravel() * F, np.eye(3).ravel(), p, 0, 0,
                      RoI(0, 0, 0, 0, False))


def write_bag(path: Path, frames, *, storage=StoragePlugin.SQLITE3, left="rgb8", right="rgb8",
              right_offsets_ns=None, skip_right=(), info: bool = True, messages=None) -> Path:
    """A rosbag2 with /left/image_rect and /right/image_rect (``left``/``right``: an encoding, or
    ``compressed``), CameraInfo beside them, one pair per 100 ms; ``right_offsets_ns`` shifts the
    right stamps, ``skip_right`` drops right frames; ``messages`` replaces the left image messages."""
    with Writer(path, version=9, storage_plugin=storage) as w:
        conns = {}
        for side, enc in (("left", left), ("right", right)):
            kind = CompressedImage if enc == "compressed" else Image
            conns[side] = w.add_connection(f"/{side}/image_rect", kind.__msgtype__, typestore=TS)
            if info:
                conns[side + "_info"] = w.add_connection(f"/{side}/camera_info", CameraInfo.__msgtype__, typestore=TS)
        for i, (lf, rf) in enumerate(frames):
            t = T0 + i * 100_000_000
            for side, img, enc in (("left", lf, left), ("right", rf, right)):
                if side == "right" and i in skip_right:
                    continue
                st = t + (right_offsets_ns or {}).get(i, 0) if side == "right" else t
                msg = (messages[i] if messages is not None and side == "left" else
                       _compressed(img, st) if enc == "compressed" else _image(img, st, enc))
                w.write(conns[side], st, TS.serialize_cdr(msg, msg.__msgtype__))
                if info:
                    m = _info(st, 0.0 if side == "left" else -F * B)
                    w.write(conns[side + "_info"], st, TS.serialize_cdr(m, CameraInfo.__msgtype__))
    return path


def _run(*args, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(EXE), *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300)


def _as_pngs(frames, folder: Path, mono: bool = False) -> None:
    """``frames`` (``(index, (left, right))``) as PNG folders L/ and R/, named by the left stamps."""
    for side in ("L", "R"):
        (folder / side).mkdir(parents=True)
    for i, (lf, rf) in frames:
        for side, img in (("L", lf), ("R", rf)):
            img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if mono else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            cv2.imwrite(str(folder / side / f"{T0 + i * 100_000_000:019d}.png"), img)


@pytest.mark.parametrize("storage, left, right", [(StoragePlugin.SQLITE3, "rgb8", "compressed"),
                                                  (StoragePlugin.MCAP, "mono8", "mono8"),
                                                  (StoragePlugin.MCAP, "bgr8", "rgb8")])
def test_a_bag_gives_the_maps_of_the_same_frames_as_files(tmp_path: Path, storage, left, right) -> None:
    frames = _frames(5)
    # right frame 2 missing (a dropped frame), right frame 3 stamped 40 ms late (out of the 5 ms tolerance)
    write_bag(tmp_path / "bag", frames, storage=storage, left=left, right=right, skip_right=(2,),
              right_offsets_ns={3: 40_000_000, 1: 2_000_000})
    r = _run("infer", "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", "--model", "sgbm",
             "--sgbm-range", "16", "--format", "pfm", "--out", "from_bag", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    said = " ".join(r.stdout.split())  # rich wraps long lines at the terminal's width
    assert "3 pairs made; dropped 2 left frames without a right frame within the tolerance, 1 right frames without a " \
           "left frame" in said, r.stdout
    kept = [(i, f) for i, f in enumerate(frames) if i in (0, 1, 4)]  # named by their left stamps, as the bag's outputs
    _as_pngs(kept, tmp_path / "png", mono=left == "mono8")
    r2 = _run("infer", "png/L", "png/R", "--model", "sgbm", "--sgbm-range", "16", "--format", "pfm", "--out", "from_png",
              cwd=tmp_path)
    assert r2.returncode == 0, r2.stderr
    made = sorted(p.name for p in (tmp_path / "from_bag").iterdir())
    assert made == sorted(p.name for p in (tmp_path / "from_png").iterdir()) and len(made) == 3
    for name in made:  # bit-identical maps
        assert (tmp_path / "from_bag" / name).read_bytes() == (tmp_path / "from_png" / name).read_bytes(), name


def test_depth_comes_from_the_bags_camera_info(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag", _frames(2), storage=StoragePlugin.MCAP)
    r = _run("infer", "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", "--model", "sgbm",
             "--sgbm-range", "16", "--format", "pfm,depth", "--out", "o", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"f {F:.1f} px, baseline {B:.4f} m" in " ".join(r.stdout.split()), r.stdout
    stem = f"{T0:019d}"
    disp, depth = read_pfm(tmp_path / "o" / f"{stem}_disp.pfm"), read_pfm(tmp_path / "o" / f"{stem}_depth.pfm")
    valid = disp > 0
    assert valid.mean() > 0.5
    np.testing.assert_allclose(depth[valid], F * B / disp[valid], rtol=1e-5)


def _hostile(kind: str):
    img = np.zeros((H, W, 3), np.uint8)
    if kind == "step":  # step * height beyond the data
        return Image(_header(T0), H, W, "rgb8", 0, W * 3 * 4, img.reshape(-1).copy())
    if kind == "huge":
        return Image(_header(T0), 100_000, 100_000, "rgb8", 0, 300_000, img.reshape(-1).copy())
    return Image(_header(T0), H, W, "yuv422_weird", 0, W * 3, img.reshape(-1).copy())


@pytest.mark.parametrize("kind, words", [("step", "step"), ("huge", "100000x100000"), ("encoding", "encoding"),
                                         ("truncated", "bag"), ("topic", "no topic /nope")])
def test_a_hostile_bag_is_one_line_and_nothing_is_written(tmp_path: Path, kind: str, words: str) -> None:
    frames = _frames(1)
    messages = [_hostile(kind)] if kind in ("step", "huge", "encoding") else None
    write_bag(tmp_path / "bag", frames, storage=StoragePlugin.MCAP, messages=messages, info=False)
    if kind == "truncated":
        data = next((tmp_path / "bag").glob("*.mcap"))
        data.write_bytes(data.read_bytes()[: data.stat().st_size // 3])
    topic = "/nope" if kind == "topic" else "/left/image_rect"
    r = _run("infer", "bag", "--left-topic", topic, "--right-topic", "/right/image_rect", "--model", "sgbm",
             "--out", "o", cwd=tmp_path)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(err) == 1 and words in err[0] and "Traceback" not in r.stderr, r.stdout + r.stderr
    assert not (tmp_path / "o").exists()


def test_topics_without_a_bag_and_a_bag_without_topics_are_refused(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag", _frames(1))
    r = _run("infer", "bag", "--model", "sgbm", cwd=tmp_path)
    assert r.returncode == 1 and "--left-topic and --right-topic" in r.stderr, r.stderr
    (tmp_path / "l.png").write_bytes(b"")
    r = _run("infer", "l.png", "l.png", "--left-topic", "/a", "--model", "sgbm", cwd=tmp_path)
    assert r.returncode == 1 and "not a bag" in r.stderr, r.stderr


def test_doctor_checks_a_bags_first_pair(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag", _frames(2))
    r = _run("doctor", "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", cwd=tmp_path)
    said = " ".join(r.stdout.split())
    assert "2 pairs made; no frame dropped; checking the first pair" in said and "Traceback" not in r.stderr, r.stdout + r.stderr
    assert "size" in said and r.returncode in (0, 1)  # the checks ran (a 48x96 random scene may be unmatchable)


def test_bag_out_holds_each_pairs_results_stamped_as_its_frames(tmp_path: Path) -> None:
    """--bag-out read back with rosbags: the topics' types, stamps, frame ids and encodings; the
    disparity equals the PFM the run wrote, depth is f B / d from the bag's CameraInfo; the input
    bag is untouched."""
    from rosbags.rosbag2 import Reader

    write_bag(tmp_path / "bag", _frames(3), storage=StoragePlugin.SQLITE3)
    before = {p.name: p.read_bytes() for p in (tmp_path / "bag").iterdir()}
    r = _run("infer", "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", "--model", "sgbm",
             "--sgbm-range", "16", "--format", "pfm,ply", "--out", "o", "--bag-out", "results", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "wrote results (ROS 2 bag" in " ".join(r.stdout.split()), r.stdout
    assert {p.name: p.read_bytes() for p in (tmp_path / "bag").iterdir()} == before
    stamps = [T0 + i * 100_000_000 for i in range(3)]
    seen: dict[str, list] = {}
    with Reader(tmp_path / "results") as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, t, raw in reader.messages():
            seen.setdefault(conn.topic, []).append((t, TS.deserialize_cdr(raw, conn.msgtype)))
    assert types == {"/stereorisk/disparity": "stereo_msgs/msg/DisparityImage", "/stereorisk/depth": "sensor_msgs/msg/Image",
                     "/stereorisk/points": "sensor_msgs/msg/PointCloud2"}
    for topic, msgs in seen.items():
        assert [t for t, _ in msgs] == stamps, topic
        for t, m in msgs:
            assert m.header.frame_id == "cam_left" and m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == t
    for (t, d), (_, z) in zip(seen["/stereorisk/disparity"], seen["/stereorisk/depth"]):
        assert d.image.encoding == z.encoding == "32FC1" and (d.f, d.t) == (pytest.approx(F), pytest.approx(B))
        disp = np.frombuffer(d.image.data.tobytes(), "<f4").reshape(H, W)
        np.testing.assert_array_equal(disp, read_pfm(tmp_path / "o" / f"{t:019d}_disp.pfm"))
        depth = np.frombuffer(z.data.tobytes(), "<f4").reshape(H, W)
        ok = disp > 0
        np.testing.assert_allclose(depth[ok], F * B / disp[ok], rtol=1e-5)
    cloud = seen["/stereorisk/points"][0][1]
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "rgb"] and cloud.point_step == 16
    xyz = np.frombuffer(cloud.data.tobytes(), "<f4").reshape(-1, 4)[:, :3]
    assert len(xyz) > 0 and np.isfinite(xyz).all() and (xyz[:, 2] > 0).all()


def test_bag_out_never_replaces_the_input_or_an_existing_bag(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag", _frames(1))
    (tmp_path / "taken").mkdir()
    for target, words in (("bag", "input bag"), ("bag/x", "input bag"), ("taken", "exists already")):
        r = _run("infer", "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", "--model",
                 "sgbm", "--out", "o", "--bag-out", target, cwd=tmp_path)
        assert r.returncode == 1 and words in r.stderr and not (tmp_path / "o").exists(), r.stderr
    assert not list((tmp_path / "taken").iterdir())


def test_bag_out_carries_the_risk_and_the_depth_interval_of_the_shipped_model(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag", _frames(1), storage=StoragePlugin.MCAP)
    r = _run("infer", "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", "--format",
             "risk,interval,depth", "--out", "o", "--bag-out", "results", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    from rosbags.rosbag2 import Reader

    got = {}
    with Reader(tmp_path / "results") as reader:
        for conn, _, raw in reader.messages():
            got[conn.topic] = TS.deserialize_cdr(raw, conn.msgtype)
    assert set(got) == {f"/stereorisk/{k}" for k in ("disparity", "depth", "risk", "depth_lower", "depth_upper")}
    stem = f"{T0:019d}"

    def image(topic: str) -> np.ndarray:
        return np.frombuffer(got[topic].data.tobytes(), "<f4").reshape(H, W)

    np.testing.assert_array_equal(image("/stereorisk/risk"), read_pfm(tmp_path / "o" / f"{stem}_risk.pfm"))
    for end in ("lower", "upper"):  # the depth interval's ends: the files the run wrote beside the maps
        np.testing.assert_array_equal(image(f"/stereorisk/depth_{end}"), read_pfm(tmp_path / "o" / f"{stem}_depth_{end}.pfm"))
    near, far = image("/stereorisk/depth_lower"), image("/stereorisk/depth_upper")
    both = np.isfinite(near) & np.isfinite(far)
    assert both.mean() > 0.5 and (near[both] <= far[both] + 1e-6).all()


def test_a_run_that_fails_midway_leaves_an_openable_partial_bag(tmp_path: Path) -> None:
    """A compressed frame whose PNG header is fine and whose body is not passes the first pass and
    fails when decoded, after a pair was written: no results bag, and the partial one opens with
    rosbags and holds the finished pair (what --resume continues)."""
    from rosbags.rosbag2 import Reader

    frames = _frames(3)
    ok, png = cv2.imencode(".png", frames[1][0])
    broken = CompressedImage(_header(T0 + 100_000_000), "png", np.frombuffer(png.tobytes()[:60] + bytes(200), np.uint8).copy())
    good = [_compressed(f[0], T0 + i * 100_000_000) for i, f in enumerate(frames)]
    write_bag(tmp_path / "bag", frames, left="compressed", messages=[good[0], broken, good[2]])
    r = _run("infer", "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", "--model", "sgbm",
             "--out", "o", "--bag-out", "results", cwd=tmp_path)
    assert r.returncode == 1 and "does not decode" in r.stderr and "Traceback" not in r.stderr, r.stdout + r.stderr
    assert not (tmp_path / "results").exists()
    with Reader(tmp_path / ".results.partial" / "bag") as reader:
        assert {t for _, t, _ in reader.messages()} == {T0}
    r = _run("infer", "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", "--model", "sgbm",
             "--out", "o", "--bag-out", "results", cwd=tmp_path)
    assert r.returncode == 1 and "--resume to continue" in r.stderr, r.stderr  # never started over silently


def _main(monkeypatch, *args: str) -> int:
    from stereorisk.cli import app as cli

    monkeypatch.setattr(sys, "argv", ["stereorisk", *map(str, args)])
    with pytest.raises(SystemExit) as exit_:
        cli.main()
    return exit_.value.code


def test_an_interrupted_bag_run_resumes_to_the_bag_of_an_uninterrupted_one(tmp_path: Path, monkeypatch) -> None:
    from rosbags.rosbag2 import Reader

    from stereorisk.infer.processing import PairProcessor

    write_bag(tmp_path / "bag", _frames(5), storage=StoragePlugin.MCAP)
    args = ["infer", tmp_path / "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect",
            "--model", "sgbm", "--sgbm-range", "16", "--format", "pfm,ply"]
    assert _main(monkeypatch, *args, "--out", tmp_path / "full", "--bag-out", tmp_path / "full.bag") == 0
    real, calls = PairProcessor.compute, []

    def interrupted(self, left, right):
        calls.append(1)
        if len(calls) == 3:  # Ctrl-C while the third pair computes
            raise KeyboardInterrupt
        return real(self, left, right)

    monkeypatch.setattr(PairProcessor, "compute", interrupted)
    assert _main(monkeypatch, *args, "--out", tmp_path / "part", "--bag-out", tmp_path / "part.bag") == 130
    assert not (tmp_path / "part.bag").exists()
    monkeypatch.setattr(PairProcessor, "compute", real)
    assert _main(monkeypatch, *args, "--out", tmp_path / "part", "--bag-out", tmp_path / "part.bag", "--resume") == 0

    def messages(path: Path) -> list:
        with Reader(path) as reader:
            return sorted((c.topic, t, bytes(raw)) for c, t, raw in reader.messages())

    assert messages(tmp_path / "part.bag") == messages(tmp_path / "full.bag")  # every pair once, the same bytes
    assert not (tmp_path / ".part.bag.partial").exists()
    assert sorted(p.name for p in (tmp_path / "part").iterdir()) == sorted(p.name for p in (tmp_path / "full").iterdir())



def test_rerun_recording_holds_the_entities_shapes_and_stamps(tmp_path: Path) -> None:
    """--rerun read back with Rerun's own reader: the camera, the left view, the disparity and depth
    at the frames' size, the points, each on the bag's stamps; disparity values as the PFMs hold."""
    chunk = pytest.importorskip("rerun.chunk")
    write_bag(tmp_path / "bag", _frames(3), storage=StoragePlugin.MCAP)
    r = _run("infer", "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", "--model", "sgbm",
             "--sgbm-range", "16", "--format", "pfm", "--out", "o", "--rerun", "run.rrd", cwd=tmp_path)
    assert r.returncode == 0 and "wrote run.rrd (Rerun recording, 3 frames" in " ".join(r.stdout.split()), r.stdout + r.stderr
    rows: dict[str, list] = {}
    for c in chunk.RrdReader(tmp_path / "run.rrd").stream().to_chunks():
        rows.setdefault(c.entity_path, []).append(c.to_record_batch())
    assert {"/world/camera", "/world/camera/image", "/world/camera/disparity", "/world/camera/depth",
            "/world/points"} <= set(rows)
    pinhole = rows["/world/camera"][0]
    assert pinhole.column("Pinhole:resolution").to_pylist() == [[[float(W), float(H)]]]
    assert pinhole.column("Pinhole:image_from_camera").to_pylist()[0][0][0] == pytest.approx(F)
    stamps = [T0 + i * 100_000_000 for i in range(3)]
    for entity in ("/world/camera/image", "/world/camera/disparity", "/world/camera/depth", "/world/points"):
        got = [t.value for b in rows[entity] for t in b.column("stamp").to_pylist()]
        assert got == stamps, entity
    disp = [b for b in rows["/world/camera/disparity"]]
    fmt = disp[0].column("DepthImage:format").to_pylist()[0][0]
    assert (fmt["width"], fmt["height"]) == (W, H)
    first = np.frombuffer(bytes(disp[0].column("DepthImage:buffer").to_pylist()[0][0]), "<f4").reshape(H, W)
    want = np.nan_to_num(read_pfm(tmp_path / "o" / f"{T0:019d}_disp.pfm"), nan=0.0)
    np.testing.assert_array_equal(first, want)


def test_eval_rerun_records_prediction_ground_truth_and_error_per_pair(tmp_path: Path) -> None:
    """The recording's prediction and ground truth are the maps eval scored: their pooled EPE is the
    one its table reports."""
    import json

    chunk = pytest.importorskip("rerun.chunk")
    r = _run("eval", "synthetic", "--limit", "2", "--size", "64x128", "--textures", "procedural", "--model", "sgbm",
             "--rerun", "e.rrd", "--json", "e.json", cwd=tmp_path)
    assert r.returncode == 0 and "wrote e.rrd" in r.stdout, r.stdout + r.stderr
    rows: dict[str, list] = {}
    for c in chunk.RrdReader(tmp_path / "e.rrd").stream().to_chunks():
        rows.setdefault(c.entity_path, []).append(c.to_record_batch())
    for entity in ("/eval/image", "/eval/prediction", "/eval/ground_truth", "/eval/error", "/eval/name"):
        assert [p for b in rows[entity] for p in b.column("pair").to_pylist()] == [0, 1], entity
    fmt = rows["/eval/ground_truth"][0].column("DepthImage:format").to_pylist()[0][0]
    assert (fmt["width"], fmt["height"]) == (128, 64)

    def maps(entity: str) -> np.ndarray:
        return np.concatenate([np.frombuffer(bytes(buf[0]), "<f4") for b in rows[entity]
                               for buf in b.column("DepthImage:buffer").to_pylist()])

    truth, pred = maps("/eval/ground_truth"), maps("/eval/prediction")
    scored = (truth > 0) & (truth < 192)
    epe = json.loads((tmp_path / "e.json").read_text())["metrics"]["all"]["EPE"]
    assert np.abs(pred[scored] - truth[scored]).mean() == pytest.approx(epe, rel=1e-3)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_rerun_streams_to_a_running_viewer_and_refuses_when_none_answers(tmp_path: Path) -> None:
    """--rerun rerun+http://...: a headless Rerun receiver (``rerun --test-receive``) gets the run's
    messages; with no viewer at the address the run is one line, exit 1, nothing written."""
    import socket
    import time

    pytest.importorskip("rerun")
    write_bag(tmp_path / "bag", _frames(2), storage=StoragePlugin.MCAP)
    args = ["infer", "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", "--model", "sgbm",
            "--sgbm-range", "16", "--format", "pfm"]
    nobody = _free_port()
    r = _run(*args, "--out", "o1", "--rerun", f"rerun+http://127.0.0.1:{nobody}/proxy", cwd=tmp_path)
    assert r.returncode == 1 and "no Rerun viewer answers" in r.stderr and not (tmp_path / "o1").exists(), r.stderr
    port = _free_port()
    log = open(tmp_path / "receiver.log", "w")
    receiver = subprocess.Popen([sys.executable, "-m", "rerun", "--test-receive", "--port", str(port)], stdout=log,
                                stderr=subprocess.STDOUT)
    try:
        for _ in range(100):  # until it listens
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        r = _run(*args, "--out", "o2", "--rerun", f"rerun+http://127.0.0.1:{port}/proxy", cwd=tmp_path)
        assert r.returncode == 0 and f"streamed 2 frames to the Rerun viewer at rerun+http://127.0.0.1:{port}" in \
            " ".join(r.stdout.split()), r.stdout + r.stderr
        for _ in range(50):
            if "Received first message" in (tmp_path / "receiver.log").read_text():
                break
            time.sleep(0.1)
        assert "Received first message" in (tmp_path / "receiver.log").read_text()
    finally:
        receiver.kill()
        receiver.wait()
        log.close()


def _maps(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.suffix in (".pfm", ".png")}


def test_raw_views_in_a_bag_are_rectified_as_raw_files_are(tmp_path: Path) -> None:
    """--rectify on a bag of a rig's raw views: the maps of the same raw frames as PNG files with
    --rectify, byte for byte, and the plane's known disparity."""
    from stereorisk.camera.rig import write_rig

    from . import rig_views

    rect = rig_views.rectified_rig(rig_views.known_rig())
    write_rig(tmp_path / "rig.yaml", rect)
    d0 = 12
    *_, raw_l, raw_r = rig_views.raw_plane(rect, d0)
    write_bag(tmp_path / "bag", [(raw_l, raw_r)], storage=StoragePlugin.MCAP, info=False)
    _as_pngs([(0, (raw_l, raw_r))], tmp_path / "png")
    flags = ("--model", "sgbm", "--sgbm-range", "32", "--format", "pfm,depth", "--rectify", "rig.yaml")
    r = _run("infer", "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", *flags,
             "--out", "from_bag", cwd=tmp_path)
    assert r.returncode == 0 and "rectified left view's frame" in " ".join(r.stdout.split()), r.stdout + r.stderr
    r2 = _run("infer", "png/L", "png/R", *flags, "--out", "from_png", cwd=tmp_path)
    assert r2.returncode == 0, r2.stdout + r2.stderr
    made = _maps(tmp_path / "from_bag")
    assert made == _maps(tmp_path / "from_png") and len(made) == 3  # disp.pfm, depth.pfm, depth.png
    disp = read_pfm(tmp_path / "from_bag" / f"{T0:019d}_disp.pfm")[40:-40, 50:-50]
    assert np.mean(np.abs(disp - d0) < 0.5) > 0.9, np.nanmedian(disp)


def test_max_risk_on_a_bag_drops_the_pixels_it_drops_on_files(tmp_path: Path) -> None:
    """--max-risk on a bag (the shipped model): the PFMs of the same frames as files, NaN where the
    risk is above the threshold, and the output bag's disparity and risk NaN at those pixels."""
    from rosbags.rosbag2 import Reader

    frames = _frames(2, seed=3)
    write_bag(tmp_path / "bag", frames, storage=StoragePlugin.MCAP)
    _as_pngs(list(enumerate(frames)), tmp_path / "png")
    r = _run("infer", "png/L", "png/R", "--format", "risk", "--out", "risk", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    risk = read_pfm(tmp_path / "risk" / f"{T0:019d}_risk.pfm")
    threshold = float(np.median(risk))  # about half the pixels of the first pair dropped
    keep = ["--max-risk", f"{threshold:.6f}", "--format", "pfm,risk"]
    r = _run("infer", "bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect", *keep,
             "--out", "from_bag", "--bag-out", "results", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    r2 = _run("infer", "png/L", "png/R", *keep, "--out", "from_png", cwd=tmp_path)
    assert r2.returncode == 0, r2.stdout + r2.stderr
    assert _maps(tmp_path / "from_bag") == _maps(tmp_path / "from_png")
    disp = read_pfm(tmp_path / "from_bag" / f"{T0:019d}_disp.pfm")
    want_dropped = read_pfm(tmp_path / "from_bag" / f"{T0:019d}_risk.pfm") > float(f"{threshold:.6f}")
    assert 0.3 < want_dropped.mean() < 0.7
    np.testing.assert_array_equal(np.isnan(disp), want_dropped)
    with Reader(tmp_path / "results") as reader:
        got = {(conn.topic, t): TS.deserialize_cdr(raw, conn.msgtype) for conn, t, raw in reader.messages()}
    shown = np.frombuffer(got["/stereorisk/disparity", T0].image.data.tobytes(), "<f4").reshape(H, W)
    np.testing.assert_array_equal(shown, disp)
    shown_risk = np.frombuffer(got["/stereorisk/risk", T0].data.tobytes(), "<f4").reshape(H, W)
    assert np.isnan(shown_risk[want_dropped]).all() and np.isfinite(shown_risk[~want_dropped]).all()


def _load_make_bag():
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_bag", Path(__file__).parents[1] / "samples" / "make_bag.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_sample_bag_through_the_docs_commands_decodes_from_its_own_schemas(tmp_path: Path) -> None:
    """samples/make_bag.py's bag through docs/ros.md's commands (the shipped model): the results bag
    decoded by the ``mcap`` reader from the schemas stored in the file (as Foxglove reads it, not
    with rosbags' type store): every topic on every stamp, depth f B / d, the cloud's uncertainty
    field; the Rerun recording's points coloured by their depth interval's width."""
    mcap_reader = pytest.importorskip("mcap.reader")
    mcap_ros2 = pytest.importorskip("mcap_ros2.decoder")
    chunk = pytest.importorskip("rerun.chunk")
    make_bag = _load_make_bag()
    stamps = make_bag.make_bag(tmp_path / "sample_bag", count=2)  # two of the three pairs: the test's time
    r = subprocess.run([sys.executable, str(Path(__file__).parents[1] / "samples" / "make_bag.py"), "sample_bag"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert r.returncode != 0 and "exists already" in r.stderr  # the script never writes over a bag
    r = _run("infer", "sample_bag", "--left-topic", "/left/image_rect", "--right-topic", "/right/image_rect",
             "--format", "pfm,risk,interval,ply", "--bag-out", "results", "--rerun", "run.rrd", "--out", "o", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    files = list((tmp_path / "results").glob("*.mcap"))
    assert len(files) == 1
    seen: dict[str, list] = {}
    with files[0].open("rb") as f:
        reader = mcap_reader.make_reader(f, decoder_factories=[mcap_ros2.DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            seen.setdefault(channel.topic, []).append((message.log_time, schema.name, decoded))
    assert {t: {m[1] for m in msgs} for t, msgs in seen.items()} == {
        "/stereorisk/disparity": {"stereo_msgs/msg/DisparityImage"}, "/stereorisk/depth": {"sensor_msgs/msg/Image"},
        "/stereorisk/risk": {"sensor_msgs/msg/Image"}, "/stereorisk/depth_lower": {"sensor_msgs/msg/Image"},
        "/stereorisk/depth_upper": {"sensor_msgs/msg/Image"}, "/stereorisk/points": {"sensor_msgs/msg/PointCloud2"}}
    fb = make_bag.F * make_bag.BASELINE
    for topic, msgs in seen.items():
        assert [m[0] for m in msgs] == stamps, topic
    for (t, _, d), (_, _, z) in zip(seen["/stereorisk/disparity"], seen["/stereorisk/depth"]):
        assert (d.f, d.t, d.header.frame_id) == (pytest.approx(make_bag.F), pytest.approx(make_bag.BASELINE), "camera_left")
        disp = np.frombuffer(bytes(d.image.data), "<f4").reshape(d.image.height, d.image.width)
        np.testing.assert_array_equal(disp, read_pfm(tmp_path / "o" / f"{t:019d}_disp.pfm"))
        depth = np.frombuffer(bytes(z.data), "<f4").reshape(z.height, z.width)
        ok = disp > 0
        np.testing.assert_allclose(depth[ok], fb / disp[ok], rtol=1e-5)
    cloud = seen["/stereorisk/points"][0][2]
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "rgb", "uncertainty"] and cloud.width > 1000
    # the recording: each point of world/points_uncertainty coloured (rel, 1 - rel, 0) by its depth
    # interval's width relative to its depth, recomputed here from the interval PFMs the run wrote
    found = {}
    for c in chunk.RrdReader(tmp_path / "run.rrd").stream().to_chunks():
        if c.entity_path in ("/world/points", "/world/points_uncertainty"):
            found.setdefault(c.entity_path, []).append(c.to_record_batch())
    first = {e: b[0] for e, b in found.items()}
    assert {b.column("stamp").to_pylist()[0].value for b in first.values()} == {stamps[0]}
    xyz = np.array(first["/world/points_uncertainty"].column("Points3D:positions").to_pylist()[0], np.float32)
    colours = np.array(first["/world/points_uncertainty"].column("Points3D:colors").to_pylist()[0], np.uint32)
    assert len(xyz) == cloud.width and np.array_equal(
        xyz, np.array(first["/world/points"].column("Points3D:positions").to_pylist()[0], np.float32))
    rgb = np.stack([(colours >> 24) & 255, (colours >> 16) & 255, (colours >> 8) & 255], 1)
    u = np.rint(make_bag.F * xyz[:, 0] / xyz[:, 2] + make_bag.CX).astype(int)
    v = np.rint(make_bag.F * xyz[:, 1] / xyz[:, 2] + make_bag.CY).astype(int)
    lower = read_pfm(tmp_path / "o" / f"{stamps[0]:019d}_lower.pfm")[v, u]
    upper = read_pfm(tmp_path / "o" / f"{stamps[0]:019d}_upper.pfm")[v, u]
    rel = np.clip((fb / lower - fb / upper) / xyz[:, 2], 0, 1)
    assert np.abs(rgb[:, 0] - rel * 255).max() <= 1.01 and np.abs(rgb[:, 1] - (1 - rel) * 255).max() <= 1.01
    assert (rgb[:, 2] == 0).all() and np.ptp(rel) > 0.05  # the colours vary with the width
