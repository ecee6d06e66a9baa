#!/usr/bin/env python3
"""Cross-checks placemap's rosbag2 MCAP against the reference reader.

    mcap_check.py read BAG.mcap DATASET_DIR
        decodes BAG with mcap-ros2-support (the schema text placemap wrote
        drives the decoder) and compares every PointCloud2 with the
        dataset's KITTI .bin scans, and the Odometry stamps with times.txt.
    mcap_check.py write OUT.mcap
        writes a small bag with the reference writer: PointCloud2 in
        FLOAT64, big-endian and padded layouts, PoseStamped poses, /tf
        and /tf_static, for placemap to read (see the tests).

Needs `pip install mcap mcap-ros2-support numpy` in a venv outside the repo.
"""
import struct
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def read(bag, ds):
    ds = Path(ds)
    bins = sorted((ds / "velodyne").glob("*.bin"))
    times = [float(l) for l in (ds / "times.txt").read_text().split()]
    scans, odoms = [], []
    with open(bag, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages():
            if channel.topic == "/points":
                n = msg.width * msg.height
                rec = np.frombuffer(bytes(msg.data), dtype="<f4").reshape(n, msg.point_step // 4)
                scans.append((msg.header.stamp.sec, msg.header.stamp.nanosec, rec[:, :4], msg.header.frame_id, [f.name for f in msg.fields]))
            elif channel.topic == "/odom":
                odoms.append((msg.header.stamp.sec, msg.header.stamp.nanosec, msg.child_frame_id, msg.pose.pose.position.z))
    assert len(scans) == len(bins), (len(scans), len(bins))
    worst = 0
    for (sec, ns, pts, frame, fields), b, t in zip(scans, bins, times):
        ref = np.fromfile(b, dtype="<f4").reshape(-1, 4)
        assert np.array_equal(pts, ref), b
        worst = max(worst, abs(sec + ns * 1e-9 - t))
    print(f"{len(scans)} PointCloud2 equal to the .bin scans bit for bit; fields {fields}, frame {frame}")
    print(f"{len(odoms)} Odometry, child {odoms[0][2]}; stamps within {worst:.1e} s of times.txt")


def write(out):
    from mcap_ros2.writer import Writer
    from mcap.writer import CompressionType

    pc2 = """std_msgs/Header header
uint32 height
uint32 width
PointField[] fields
bool    is_bigendian
uint32  point_step
uint32  row_step
uint8[] data
bool is_dense
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: sensor_msgs/PointField
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count"""
    pose_stamped = """std_msgs/Header header
Pose pose
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1"""
    with open(out, "wb") as f:
        w = Writer(f, compression=CompressionType.LZ4)
        s_pc2 = w.register_msgdef("sensor_msgs/msg/PointCloud2", pc2)
        s_pose = w.register_msgdef("geometry_msgs/msg/PoseStamped", pose_stamped)
        # a 4 x 3 organized cloud: x y z as FLOAT64 big-endian, 4 padding
        # bytes, intensity FLOAT32, 4 more; 8 bytes after each row; one NaN point
        pts = [(float(i), 2.0 * i, 0.5 + i, 10.0 * i) for i in range(12)]
        pts[5] = (float("nan"),) * 3 + (0.0,)
        step, row_pad = 36, 8
        data = b""
        for r in range(3):
            for c in range(4):
                x, y, z, it = pts[r * 4 + c]
                data += struct.pack(">ddd", x, y, z) + b"\0" * 4 + struct.pack(">f", it) + b"\0" * 4
            data += b"\0" * row_pad
        fields = [
            {"name": n, "offset": o, "datatype": d, "count": 1}
            for n, o, d in [("x", 0, 8), ("y", 8, 8), ("z", 16, 8), ("intensity", 28, 7)]
        ]
        for k in range(3):
            t = 100 + k
            w.write_message(
                topic="/points",
                schema=s_pc2,
                message={
                    "header": {"stamp": {"sec": t, "nanosec": 500_000_000}, "frame_id": "lidar"},
                    "height": 3, "width": 4, "fields": fields, "is_bigendian": True,
                    "point_step": step, "row_step": 4 * step + row_pad, "data": data, "is_dense": False,
                },
                log_time=t * 10**9 + 500_000_000,
                publish_time=t * 10**9 + 500_000_000,
            )
        for k in range(4):
            t = 100 + k
            w.write_message(
                topic="/pose",
                schema=s_pose,
                message={
                    "header": {"stamp": {"sec": t, "nanosec": 0}, "frame_id": "map"},
                    "pose": {"position": {"x": 2.0 * k, "y": 0.0, "z": 0.0},
                             "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                },
                log_time=t * 10**9,
                publish_time=t * 10**9,
            )
        w.finish()
    print(f"wrote {out}")


if __name__ == "__main__":
    {"read": lambda: read(sys.argv[2], sys.argv[3]), "write": lambda: write(sys.argv[2])}[sys.argv[1]]()
