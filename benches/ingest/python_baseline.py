#!/usr/bin/env python3
"""The Python baseline of `make bench` for ingest: the same job as `mcrl ingest`, written
straightforwardly with the Python `mcap` reader (+ mcap-ros1/ros2 decoders), numpy, Pillow and
pyarrow: decode every mapped topic, interpolate onto the 400 Hz grid, average to 40 Hz, cut
6 s windows every 2 s, take the first camera frame of each window (lower half, 448x112 JPEG)
and write frames and triplets Parquet files with zstd.

  python_baseline.py OUT_DIR LOG.mcap [LOG.mcap ...]     prints {"seconds": ..., "bytes": ...}

"seconds" is what the script times itself: `time.perf_counter()` around the loop over the logs
(reading, decoding, resampling, the JPEG work and writing the Parquet files), after the
interpreter has started and numpy, pyarrow, Pillow and mcap are imported; neither is in it.
`scripts/bench.sh` also times the whole process (exec to exit), as it times `mcrl ingest`, and
reports both.
"""

from __future__ import annotations

import io
import json
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from mcap.reader import make_reader
from mcap_ros1.decoder import DecoderFactory as Ros1Decoders
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders
from PIL import Image

CHANNELS = {
    "/cmd": [("throttle_cmd", "twist.linear.x"), ("steer_cmd", "twist.angular.z")],
    "/multisense/imu/imu_data": [
        ("gyro_x", "angular_velocity.x"), ("gyro_y", "angular_velocity.y"), ("gyro_z", "angular_velocity.z"),
        ("accel_x", "linear_acceleration.x"), ("accel_y", "linear_acceleration.y"), ("accel_z", "linear_acceleration.z"),
    ],
    "/controls": [("ctrl_throttle", "throttle"), ("ctrl_brake", "brake")],
    "/shock_pos": [("shock_fl", "front_left"), ("shock_fr", "front_right"), ("shock_rl", "rear_left"), ("shock_rr", "rear_right")],
    "/odometry/filtered_odom": [
        ("pos_x", "pose.pose.position.x"), ("pos_y", "pose.pose.position.y"), ("pos_z", "pose.pose.position.z"),
        ("quat_x", "pose.pose.orientation.x"), ("quat_y", "pose.pose.orientation.y"),
        ("quat_z", "pose.pose.orientation.z"), ("quat_w", "pose.pose.orientation.w"),
    ],
    "/wheel_rpm": [("rpm_fl", "front_left"), ("rpm_fr", "front_right"), ("rpm_rl", "rear_left"), ("rpm_rr", "rear_right")],
}
CAMERA = "/multisense/left/image_rect_color"
ORDER = ["throttle_cmd", "steer_cmd", "gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z",
         "ctrl_throttle", "ctrl_brake", "brake_on", "throttle_on", "shock_fl", "shock_fr", "shock_rl", "shock_rr",
         "pos_x", "pos_y", "pos_z", "quat_x", "quat_y", "quat_z", "quat_w", "rpm_fl", "rpm_fr", "rpm_rl", "rpm_rr"]


def field(msg, path):
    for part in path.split("."):
        msg = getattr(msg, part)
    return float(msg)


def stamp_ns(msg, log_time):
    s = msg.header.stamp
    ns = int(getattr(s, "secs", getattr(s, "sec", 0))) * 1_000_000_000 + int(getattr(s, "nsecs", getattr(s, "nanosec", 0)))
    return ns or log_time


def ingest(path: Path, out: Path) -> None:
    series = {t: ([], []) for t in CHANNELS}
    camera = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[Ros1Decoders(), Ros2Decoders()])
        for schema, channel, message, msg in reader.iter_decoded_messages():
            if channel.topic in CHANNELS:
                ts, vs = series[channel.topic]
                ts.append(stamp_ns(msg, message.log_time))
                vs.append([field(msg, p) for _, p in CHANNELS[channel.topic]])
            elif channel.topic == CAMERA:
                camera.append((stamp_ns(msg, message.log_time), bytes(msg.data)))
    t0 = max(s[0][0] for s in series.values())
    t1 = min(s[0][-1] for s in series.values())
    grid = np.arange(t0, t1 + 1, 2_500_000, dtype=np.int64)
    cols = {}
    for topic, (ts, vs) in series.items():
        ts = np.asarray(ts, dtype=np.int64)
        vs = np.asarray(vs, dtype=np.float64)
        for k, (name, _) in enumerate(CHANNELS[topic]):
            if topic == "/cmd":
                idx = np.searchsorted(ts, grid, side="right") - 1
                cols[name] = vs[idx, k]
            else:
                cols[name] = np.interp(grid, ts, vs[:, k])
    pos0 = np.asarray(series["/odometry/filtered_odom"][1][0][:3])
    for k, name in enumerate(["pos_x", "pos_y", "pos_z"]):
        cols[name] = cols[name] - pos0[k]
    n = len(grid) // 10
    frames = {name: cols[name][: n * 10].reshape(n, 10).mean(axis=1) for name in cols}
    q = np.stack([frames[c] for c in ["quat_x", "quat_y", "quat_z", "quat_w"]], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for k, c in enumerate(["quat_x", "quat_y", "quat_z", "quat_w"]):
        frames[c] = q[:, k]
    frames["brake_on"] = (frames["ctrl_brake"] > 50).astype(np.float64)
    frames["throttle_on"] = (frames["ctrl_throttle"] > 50).astype(np.float64)
    t_ns = grid[: n * 10 : 10]
    table = pa.table({"t_ns": t_ns, **{c: frames[c].astype(np.float32) for c in ORDER}})
    pq.write_table(table, out / f"{path.stem}-frames.parquet", compression="zstd")
    matrix = np.stack([frames[c] for c in ORDER], axis=1).astype(np.float32)
    cam_t = np.asarray([c[0] for c in camera], dtype=np.int64)
    rows = {"triplet_id": [], "image": [], "state": [], "action": []}
    for start in range(0, n - 240 + 1, 80):
        j = int(np.searchsorted(cam_t, t_ns[start]))
        if j >= len(camera):
            continue
        img = Image.open(io.BytesIO(camera[j][1])).convert("RGB")
        w, h = img.size
        img = img.crop((0, h // 2, w, h)).resize((448, 112), Image.BILINEAR)
        buf = io.BytesIO()
        img.save(buf, format="JPEG", quality=90)
        window = matrix[start : start + 240]
        rows["triplet_id"].append(f"{path.stem}:{start}")
        rows["image"].append(buf.getvalue())
        rows["state"].append(window[:, 2:].reshape(-1))
        rows["action"].append(window[:, :2].reshape(-1))
    pq.write_table(pa.table({
        "triplet_id": rows["triplet_id"],
        "image": pa.array(rows["image"], type=pa.binary()),
        "state": pa.array(rows["state"], type=pa.list_(pa.float32(), 6000)),
        "action": pa.array(rows["action"], type=pa.list_(pa.float32(), 480)),
    }), out / f"{path.stem}-triplets.parquet", compression="zstd", row_group_size=256)


def main() -> int:
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    files = [Path(p) for p in sys.argv[2:]]
    started = time.perf_counter()
    for f in files:
        ingest(f, out)
    print(json.dumps({"seconds": time.perf_counter() - started, "bytes": sum(f.stat().st_size for f in files)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
