"""A thesis bag plus a camera topic no role uses, for the import's memory measurement (issue #15).

    python make_camera_bag.py BAG OUT.bag [RATE_HZ]

OUT.bag (written by rosbags, uncompressed chunks) holds every connection and message of BAG and
`/desistek_saga/camera/image_raw` (sensor_msgs/Image, 640 × 480 rgb8, 921 600 bytes a frame) at
RATE_HZ (default 10) over BAG's time span: most of its bytes are camera frames.
docs/benchmarks.md ("Import memory") gives the command and the numbers.
"""

import sys
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Reader, Writer
from rosbags.typesys import Stores, get_typestore

src, dst = Path(sys.argv[1]), Path(sys.argv[2])
rate = float(sys.argv[3]) if len(sys.argv) > 3 else 10.0
ts = get_typestore(Stores.ROS1_NOETIC)
Image, Header, Time = ts.types["sensor_msgs/msg/Image"], ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
dst.unlink(missing_ok=True)
with Reader(src) as r, Writer(dst) as w:
    conns = {}
    for c in r.connections:
        d = c.msgdef
        conns[c.id] = w.add_connection(c.topic, c.msgtype, msgdef=d if isinstance(d, str) else d.data, md5sum=c.digest)
    cam = w.add_connection("/desistek_saga/camera/image_raw", "sensor_msgs/msg/Image", typestore=ts)
    pixels = np.random.default_rng(1).integers(0, 256, 640 * 480 * 3, dtype=np.uint8)
    frames = []
    t, k = r.start_time, 0
    while t < r.end_time:
        frames.append(t)
        t = r.start_time + int(round((k := k + 1) * 1e9 / rate))
    pending = iter(frames)
    nxt = next(pending, None)
    def frame(t, seq):
        h = Header(seq=seq, stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="camera")
        return ts.serialize_ros1(Image(header=h, height=480, width=640, encoding="rgb8", is_bigendian=0, step=1920, data=pixels), "sensor_msgs/msg/Image")
    seq = 0
    for c, t, raw in r.messages():
        while nxt is not None and nxt <= t:
            w.write(cam, nxt, frame(nxt, seq)); seq += 1
            nxt = next(pending, None)
        w.write(conns[c.id], t, raw)
    while nxt is not None:
        w.write(cam, nxt, frame(nxt, seq)); seq += 1
        nxt = next(pending, None)
print(f"{dst}: {dst.stat().st_size} bytes, {seq} camera frames")
