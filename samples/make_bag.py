"""A small ROS 2 bag from the sample pairs, to try `infer BAG` without a robot (not shipped):

    python samples/make_bag.py /tmp/sample_bag            # MCAP storage; --sqlite for SQLite

It holds what a stereo camera driver records (docs/ros.md): `/left/image_rect` and
`/right/image_rect` (`sensor_msgs/Image`, rgb8, 256x512) and `/left/camera_info` and
`/right/camera_info` (`sensor_msgs/CameraInfo`, the virtual camera of `samples/synthetic/calib.txt`:
f 400 px, principal point (255.5, 127.5), baseline 0.1 m, so the right camera's `P[0,3] = -f B`),
the three scenes of `samples/synthetic/` ten frames per second apart, frame id `camera_left`.
Needs the `ros` extra (rosbags, pure Python). The bag directory must not exist yet.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent
F, CX, CY, BASELINE = 400.0, 255.5, 127.5, 0.1  # px, px, px, m: samples/synthetic/calib.txt
T0 = 1_700_000_000 * 10**9  # ns; one frame each 100 ms


def make_bag(out: Path, mcap: bool = True, frame_id: str = "camera_left", count: int | None = None) -> list[int]:
    """Write the bag (the first ``count`` sample pairs; None: all); returns the frames' stamps (ns),
    in order."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    image, info = ts.types["sensor_msgs/msg/Image"], ts.types["sensor_msgs/msg/CameraInfo"]
    header, stamp = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"]
    names = sorted(p.name for p in (ROOT / "synthetic" / "left").glob("*.png"))[:count]
    stamps = [T0 + i * 100_000_000 for i in range(len(names))]
    storage = StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
    with Writer(out, version=9, storage_plugin=storage) as w:
        conns = {}
        for side in ("left", "right"):
            conns[side] = w.add_connection(f"/{side}/image_rect", image.__msgtype__, typestore=ts)
            conns[side + "_info"] = w.add_connection(f"/{side}/camera_info", info.__msgtype__, typestore=ts)
        for name, t in zip(names, stamps):
            head = header(stamp(t // 10**9, t % 10**9), frame_id)
            for side, tx in (("left", 0.0), ("right", -F * BASELINE)):
                rgb = cv2.cvtColor(cv2.imread(str(ROOT / "synthetic" / side / name), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                h, w_ = rgb.shape[:2]
                msg = image(head, h, w_, "rgb8", 0, w_ * 3, np.ascontiguousarray(rgb).reshape(-1))
                w.write(conns[side], t, ts.serialize_cdr(msg, msg.__msgtype__))
                k = np.array([F, 0, CX, 0, F, CY, 0, 0, 1], np.float64)
                p = np.array([F, 0, CX, tx, 0, F, CY, 0, 0, 0, 1, 0], np.float64)
                cam = info(head, h, w_, "plumb_bob", np.zeros(5), k, np.eye(3).ravel(), p, 0, 0, roi(0, 0, 0, 0, False))
                w.write(conns[side + "_info"], t, ts.serialize_cdr(cam, cam.__msgtype__))
    return stamps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the bag directory to create")
    parser.add_argument("--sqlite", action="store_true", help="SQLite storage instead of MCAP")
    args = parser.parse_args()
    if args.out.exists():
        raise SystemExit(f"error: {args.out} exists already; choose another path")
    stamps = make_bag(args.out, mcap=not args.sqlite)
    print(f"wrote {args.out}: {len(stamps)} stereo pairs with CameraInfo")


if __name__ == "__main__":
    main()
