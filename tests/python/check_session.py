#!/usr/bin/env python3
"""Independent check of a sensorbox session with the ROS 2 readers users have.

usage: check_session.py SESSION_DIR INFO_JSON

Every message of every *.mcap must decode with `mcap` + `mcap-ros2-support` and with `rosbags`
(its own CDR deserializer, types taken from the files' ros2msg schemas); per-topic counts must
equal what `sensorbox info --json` reported; decoded values must make physical sense (image
buffers of width x height x bytes-per-pixel, gravity in the accelerometer, fixes near the
manifest's origin, unit quaternions). Exit 1 with a list of problems otherwise.
"""
import glob, json, math, os, sys
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

BPP = {"rgb8": 3, "16UC1": 2, "mono8": 1}


def main():
    session, info_path = sys.argv[1], sys.argv[2]
    info = json.load(open(info_path))
    expected = {s["topic"]: s["messages"] for s in info["streams"]}
    problems = []
    counts = {}
    files = sorted(glob.glob(os.path.join(session, "*.mcap")))
    if not files:
        print(f"no .mcap in {session}")
        return 1
    for f in files:
        with open(f, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            if reader.get_header().profile != "ros2":
                problems.append(f"{f}: profile {reader.get_header().profile!r}")
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                problems.append(f"{f}: no summary/statistics (ros2 bag needs them)")
            for ch in summary.channels.values():
                if "offered_qos_profiles" not in ch.metadata:
                    problems.append(f"{f}: {ch.topic} has no offered_qos_profiles")
            for schema, channel, message, msg in reader.iter_decoded_messages():
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                name = schema.name
                if name == "sensor_msgs/msg/Image":
                    if len(msg.data) != msg.step * msg.height or msg.step != msg.width * BPP[msg.encoding]:
                        problems.append(f"{channel.topic}: image buffer {len(msg.data)} != {msg.step}x{msg.height}")
                elif name == "sensor_msgs/msg/Imu":
                    a = msg.linear_acceleration
                    g = math.sqrt(a.x ** 2 + a.y ** 2 + a.z ** 2)
                    q = msg.orientation
                    if not (9.0 < g < 10.6):
                        problems.append(f"/imu/data: |acceleration| {g:.2f} m/s^2")
                    if abs(q.w ** 2 + q.x ** 2 + q.y ** 2 + q.z ** 2 - 1) > 1e-6:
                        problems.append("/imu/data: orientation not a unit quaternion")
                elif name == "sensor_msgs/msg/NavSatFix":
                    if not (40.0 < msg.latitude < 41.0 and 17.5 < msg.longitude < 18.5):
                        problems.append(f"/gnss/fix: {msg.latitude}, {msg.longitude} far from the site")
                    if msg.position_covariance[0] <= 0:
                        problems.append("/gnss/fix: no covariance")
                elif name == "sensor_msgs/msg/CameraInfo":
                    if msg.k[0] <= 0 or msg.distortion_model != "plumb_bob":
                        problems.append(f"{channel.topic}: bad camera_info")
                # header.stamp within a second of log_time (same session clock)
                if hasattr(msg, "header"):
                    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                    if abs(stamp - message.log_time) > 1_000_000_000:
                        problems.append(f"{channel.topic}: header.stamp {stamp} far from log_time {message.log_time}")
    rosbags_counts = {}
    with AnyReader([Path(f) for f in files]) as ar:
        for conn, _t, raw in ar.messages():
            ar.deserialize(raw, conn.msgtype)
            rosbags_counts[conn.topic] = rosbags_counts.get(conn.topic, 0) + 1
    for topic in sorted(set(expected) | set(counts)):
        e, c, r = expected.get(topic), counts.get(topic), rosbags_counts.get(topic)
        if not (e == c == r):
            problems.append(f"{topic}: sensorbox info {e}, mcap-ros2-support {c}, rosbags {r}")
    total = sum(counts.values())
    for p in problems[:50]:
        print("PROBLEM", p)
    print(f"{total} messages on {len(counts)} topics in {len(files)} files decoded by mcap-ros2-support and rosbags; {len(problems)} problems")
    return 1 if problems else 0


sys.exit(main())
