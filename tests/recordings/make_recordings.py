"""Write the recordings of tests/recordings/run.sh from one ROS1 bag, with third-party tools only.

    python make_recordings.py BAG OUT_DIR

OUT_DIR gets: original.bag (a copy), ros1.mcap (ROS 1 in MCAP, written by the mcap writer from the
raw messages rosbags reads), ros1.mcap.zstd (whole-file zstd), original.bag.bz2 (whole-file bzip2),
original.bag.gz (gzip, must be refused), ros2dir/ (metadata.yaml + ros2dir_0.mcap), ros2db3/ (the
bag converted by `rosbags-convert` into a ROS 2 bag with sqlite3 storage, rosbag2 version 9, with
its message definitions), legacy.db3 (an SQLite database laid out like rosbag2's sqlite3 storage
before Iron, without message definitions, must be refused), notabag/ (a directory without
metadata.yaml, must be refused).
"""

import bz2
import gzip
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import zstandard
from mcap.writer import Writer
from rosbags.rosbag1 import Reader

bag, out = Path(sys.argv[1]), Path(sys.argv[2])
out.mkdir(parents=True, exist_ok=True)
shutil.copy(bag, out / "original.bag")


def msgdef_text(conn):
    """The connection's ROS1 message definition (rosbags keeps it as text or as a MessageDefinition)."""
    d = conn.msgdef
    return d if isinstance(d, str) else d.data


with Reader(bag) as reader, open(out / "ros1.mcap", "wb") as f:
    w = Writer(f)
    w.start(profile="ros1", library="sdpgd tests/recordings (mcap + rosbags)")
    schemas, channels = {}, {}
    for c in reader.connections:
        # rosbags names types the ROS 2 way (`nav_msgs/msg/Odometry`); a ROS 1 schema is `nav_msgs/Odometry`.
        name = c.msgtype.replace("/msg/", "/")
        if name not in schemas:
            schemas[name] = w.register_schema(name=name, encoding="ros1msg", data=msgdef_text(c).encode())
        channels[c.id] = w.register_channel(topic=c.topic, message_encoding="ros1", schema_id=schemas[name],
                                            metadata={"md5sum": c.digest})
    count = 0
    for c, t, raw in reader.messages():
        w.add_message(channel_id=channels[c.id], log_time=t, publish_time=t, data=bytes(raw), sequence=count)
        count += 1
    w.finish()
print(f"ros1.mcap: {count} messages on {len(channels)} channels")

(out / "ros1.mcap.zstd").write_bytes(zstandard.ZstdCompressor(level=3).compress((out / "ros1.mcap").read_bytes()))
(out / "original.bag.bz2").write_bytes(bz2.compress((out / "original.bag").read_bytes(), 9))
(out / "original.bag.gz").write_bytes(gzip.compress((out / "original.bag").read_bytes()[:1 << 20]))

d = out / "ros2dir"
d.mkdir(exist_ok=True)
shutil.copy(out / "ros1.mcap", d / "ros2dir_0.mcap")
(d / "metadata.yaml").write_text(
    "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n"
    "  relative_file_paths:\n    - ros2dir_0.mcap\n")

shutil.rmtree(out / "ros2db3", ignore_errors=True)
subprocess.run([str(Path(sys.executable).with_name("rosbags-convert")), "--src", str(bag), "--dst", str(out / "ros2db3"),
                "--dst-storage", "sqlite3", "--dst-version", "9"], check=True)
print("ros2db3/:", ", ".join(sorted(p.name for p in (out / "ros2db3").iterdir())))

db = sqlite3.connect(out / "legacy.db3")
db.executescript(
    "CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);"
    "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);"
    "CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL, data BLOB NOT NULL);"
    "INSERT INTO schema VALUES (3, 'humble');")
db.commit()
db.close()
(out / "notabag").mkdir(exist_ok=True)
(out / "notabag" / "readme.txt").write_text("not a recording\n")
