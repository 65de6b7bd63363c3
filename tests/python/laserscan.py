"""LaserScan logs read and written by tools that never saw sogm.

  laserscan.py write OUT.mcap   writes a ROS 2 MCAP of 5 LaserScan messages on /scan with the
                                mcap-ros2-support writer (with some no-return ranges)
  laserscan.py count LOG TOPIC  reads a bag or MCAP with rosbags

Both print {"frames", "points", "dropped", "first": [x, y]}: the scans, the ranges within
[range_min, range_max], the others, and the first kept point in the scan frame.
"""
import json
import math
import sys


def summary(scans):
    frames = points = dropped = 0
    first = None
    for s in scans:
        frames += 1
        for i, r in enumerate(s["ranges"]):
            if math.isfinite(r) and s["range_min"] <= r <= s["range_max"]:
                points += 1
                if first is None:
                    a = s["angle_min"] + i * s["angle_increment"]
                    first = [r * math.cos(a), r * math.sin(a)]
            else:
                dropped += 1
    return {"frames": frames, "points": points, "dropped": dropped, "first": first}


MSGDEF = """std_msgs/Header header
float32 angle_min
float32 angle_max
float32 angle_increment
float32 time_increment
float32 scan_time
float32 range_min
float32 range_max
float32[] ranges
float32[] intensities
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def write(out):
    from mcap_ros2.writer import Writer

    scans = []
    with open(out, "wb") as f:
        w = Writer(f)
        schema = w.register_msgdef("sensor_msgs/msg/LaserScan", MSGDEF)
        for k in range(5):
            n = 360
            ranges = [1.0 + 0.01 * i + 0.1 * k for i in range(n)]
            ranges[10] = float("inf")
            ranges[20] = 0.01  # below range_min
            ranges[30 + k] = float("nan")
            s = {
                "header": {"stamp": {"sec": 100 + k, "nanosec": 0}, "frame_id": "laser"},
                "angle_min": -math.pi,
                "angle_max": math.pi,
                "angle_increment": 2 * math.pi / n,
                "time_increment": 0.1 / n,
                "scan_time": 0.1,
                "range_min": 0.1,
                "range_max": 30.0,
                "ranges": ranges,
                "intensities": [float(i % 7) for i in range(n)],
            }
            # The wire carries float32: the counts and the first point are taken from
            # the values as stored.
            import struct

            s32 = dict(s)
            for key in ("angle_min", "angle_increment", "range_min", "range_max"):
                s32[key] = struct.unpack("f", struct.pack("f", s[key]))[0]
            s32["ranges"] = [struct.unpack("f", struct.pack("f", r))[0] for r in ranges]
            scans.append(s32)
            t = (100 + k) * 1_000_000_000
            w.write_message("/scan", schema, s, log_time=t, publish_time=t)
        w.finish()
    return summary(scans)


def count(path, topic):
    from pathlib import Path

    from rosbags.highlevel import AnyReader

    scans = []
    with AnyReader([Path(path)]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, _, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            scans.append(
                {
                    "ranges": [float(r) for r in m.ranges],
                    "range_min": float(m.range_min),
                    "range_max": float(m.range_max),
                    "angle_min": float(m.angle_min),
                    "angle_increment": float(m.angle_increment),
                }
            )
    return summary(scans)


if sys.argv[1] == "write":
    print(json.dumps(write(sys.argv[2])))
else:
    print(json.dumps(count(sys.argv[2], sys.argv[3])))
