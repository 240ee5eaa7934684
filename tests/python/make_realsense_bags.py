#!/usr/bin/env python3
"""Writes synthetic librealsense .bag recordings with pyrealsense2's software device and
recorder (the SDK's own bag writer), plus `truth.json` describing exactly what went in.

Three D435-like cameras (depth Z16, colour RGB8, IR1/IR2 Y8, per-frame metadata, depth units,
depth->colour extrinsics, info fields) and one T265-like pose recording (6DOF at 200 Hz with
tracker/mapper confidence). Some frame numbers are skipped on purpose: the reader must count
them as drops. Pixel values follow formulas of (pixel index, frame number) given in truth.json,
so a reader checks every byte without storing them.

    make_realsense_bags.py OUT_DIR [--width W --height H --frames N --cameras K --no-pose]
"""
import argparse
import array
import gc
import json
import math
import os
import sys

import pyrealsense2 as rs

# Pixel formulas (index i over bytes, or over u16 values for depth; frame number n).
PATTERN = {
    "depth": {"modulus": 60000, "step": 7},  # u16 value i: (i + 7n) % 60000
    "color": {"modulus": 251, "step": 3},  # byte i: (i + 3n) % 251
    "infra1": {"modulus": 253, "step": 5},
    "infra2": {"modulus": 241, "step": 11},
}

CAMERAS = [
    # name, serial, usb, domain, frames skipped per sensor (stereo: depth+IR share it)
    {"name": "cam_a", "serial": "841612070001", "usb": "3.2", "domain": "global_time", "skip_stereo": [], "skip_color": []},
    {"name": "cam_b", "serial": "841612070002", "usb": "3.2", "domain": "hardware_clock", "skip_stereo": [10, 11], "skip_color": [20]},
    {"name": "cam_c", "serial": "841612070003", "usb": "2.1", "domain": "system_time", "skip_stereo": [5], "skip_color": []},
]
TOA0 = 1_700_000_000_000.0
DOMAINS = {
    "global_time": rs.timestamp_domain.global_time,
    "hardware_clock": rs.timestamp_domain.hardware_clock,
    "system_time": rs.timestamp_domain.system_time,
}


def pattern_bytes(kind, n, count):
    p = PATTERN[kind]
    m, off = p["modulus"], (p["step"] * n) % p["modulus"]
    base = bytes(range(m))
    reps = (count + off) // m + 2
    return (base * reps)[off : off + count]


def pattern_depth(n, count):
    p = PATTERN["depth"]
    m, off = p["modulus"], (p["step"] * n) % p["modulus"]
    base = array.array("H", range(m))
    reps = (count + off) // m + 2
    a = base * reps
    out = a[off : off + count]
    if sys.byteorder != "little":
        out.byteswap()
    return out.tobytes()


def intrinsics(w, h, fx, fy, coeffs):
    k = rs.intrinsics()
    k.width, k.height = w, h
    k.fx, k.fy = fx, fy
    k.ppx, k.ppy = w / 2 + 0.25, h / 2 - 0.5
    k.model = rs.distortion.brown_conrady
    k.coeffs = coeffs
    return k, {"width": w, "height": h, "fx": fx, "fy": fy, "ppx": k.ppx, "ppy": k.ppy, "coeffs": coeffs}


def video_stream(kind, index, uid, w, h, fps, fmt, bpp, k):
    s = rs.video_stream()
    s.type, s.index, s.uid = kind, index, uid
    s.width, s.height, s.fps, s.bpp, s.fmt = w, h, fps, bpp, fmt
    s.intrinsics = k
    return s


def write_camera(path, cam, args, ci):
    w, h, fps, frames = args.width, args.height, 30, args.frames
    dev = rs.software_device()
    stereo = dev.add_sensor("Stereo Module")
    rgb = dev.add_sensor("RGB Camera")
    kd, td = intrinsics(w, h, 0.9 * w + ci, 0.9 * w + ci + 0.5, [0.0, 0.0, 0.0, 0.0, 0.0])
    kc, tc = intrinsics(w, h, 1.1 * w + ci, 1.1 * w + ci + 0.25, [0.125, -0.25, 0.001, 0.002, 0.0625])
    depth_p = stereo.add_video_stream(video_stream(rs.stream.depth, 0, 10 * ci + 1, w, h, fps, rs.format.z16, 2, kd))
    ir1_p = stereo.add_video_stream(video_stream(rs.stream.infrared, 1, 10 * ci + 2, w, h, fps, rs.format.y8, 1, kd))
    ir2_p = stereo.add_video_stream(video_stream(rs.stream.infrared, 2, 10 * ci + 3, w, h, fps, rs.format.y8, 1, kd))
    color_p = rgb.add_video_stream(video_stream(rs.stream.color, 0, 10 * ci + 4, w, h, fps, rs.format.rgb8, 3, kc))
    depth_units = 0.001 if ci != 1 else 0.0001
    stereo.add_read_only_option(rs.option.depth_units, depth_units)
    ext = rs.extrinsics()
    rot = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    if ci == 2:
        # A slightly rotated colour sensor (about y by ~0.02 rad), to check R is not assumed unit.
        rot = [0.9998, 0.0, -0.019998, 0.0, 1.0, 0.0, 0.019998, 0.0, 0.9998]
    ext.rotation = rot
    ext.translation = [0.015 + 0.001 * ci, 0.0001, -0.0002]
    depth_p.register_extrinsics_to(color_p, ext)
    ir2 = rs.extrinsics()
    ir2.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    ir2.translation = [-0.05, 0.0, 0.0]
    depth_p.register_extrinsics_to(ir2_p, ir2)
    depth_p.register_extrinsics_to(ir1_p, rs.extrinsics())
    firmware = f"5.13.0.{50 + ci}"
    dev.register_info(rs.camera_info.name, "Intel RealSense D435")
    dev.register_info(rs.camera_info.serial_number, cam["serial"])
    dev.register_info(rs.camera_info.firmware_version, firmware)
    dev.register_info(rs.camera_info.usb_type_descriptor, cam["usb"])
    dev.register_info(rs.camera_info.product_line, "D400")
    dev.register_info(rs.camera_info.product_id, "0B07")
    rec = rs.recorder(path, dev)
    stereo.open([depth_p, ir1_p, ir2_p])
    rgb.open(color_p)
    stereo.start(lambda f: None)
    rgb.start(lambda f: None)
    domain = DOMAINS[cam["domain"]]
    t0 = 1_700_000_000_000.0 + 1000.0 * ci if cam["domain"] != "hardware_clock" else 123_456.0
    truth_frames = []
    for n in range(1, frames + 1):
        for stream, sensor, prof, bpp, phase in (
            ("depth", stereo, depth_p, 2, 0.0),
            ("infra1", stereo, ir1_p, 1, 0.0),
            ("infra2", stereo, ir2_p, 1, 0.0),
            ("color", rgb, color_p, 3, 1.5),
        ):
            if n in (cam["skip_color"] if stream == "color" else cam["skip_stereo"]):
                continue
            ts = t0 + (n - 1) * 1000.0 / fps + phase
            meta = {
                "frame_timestamp": int(round(ts * 1000)),
                "sensor_timestamp": int(round(ts * 1000)) - 500,
                # Host realtime ms when the frame reached the host (whatever the domain).
                "time_of_arrival": int(round(TOA0 + 1000.0 * ci + (n - 1) * 1000.0 / fps + phase)) + 3,
                "actual_exposure": 8000 + n if stream != "color" else 156 + n,
            }
            for key, v in meta.items():
                sensor.set_metadata(getattr(rs.frame_metadata_value, key), v)
            f = rs.software_video_frame()
            f.pixels = pattern_depth(n, w * h) if stream == "depth" else pattern_bytes(stream, n, w * h * bpp)
            f.bpp, f.stride = bpp, w * bpp
            f.timestamp, f.domain, f.frame_number = ts, domain, n
            f.profile = prof.as_video_stream_profile()
            if stream == "depth":
                f.depth_units = depth_units
            sensor.on_video_frame(f)
            truth_frames.append({"stream": stream, "frame_number": n, "timestamp_ms": ts, "metadata": meta})
    stereo.stop()
    rgb.stop()
    stereo.close()
    rgb.close()
    del rec
    del dev
    gc.collect()
    return {
        "kind": "d435",
        "serial": cam["serial"],
        "firmware": firmware,
        "usb_type": cam["usb"],
        "domain": cam["domain"],
        "depth_units": depth_units,
        "fps": fps,
        "intrinsics": {"depth": td, "infra1": td, "infra2": td, "color": tc},
        "extrinsics_depth_to_color": {"rotation": rot, "translation": list(ext.translation)},
        "skipped": {"stereo": cam["skip_stereo"], "color": cam["skip_color"]},
        "frames": truth_frames,
    }


def write_pose(path, args):
    dev = rs.software_device()
    sensor = dev.add_sensor("Tracking Module")
    ps = rs.pose_stream()
    ps.type, ps.index, ps.uid, ps.fps, ps.fmt = rs.stream.pose, 0, 100, 200, rs.format.six_dof
    prof = sensor.add_pose_stream(ps)
    dev.register_info(rs.camera_info.name, "Intel RealSense T265")
    dev.register_info(rs.camera_info.serial_number, "925122110001")
    dev.register_info(rs.camera_info.firmware_version, "0.2.0.951")
    dev.register_info(rs.camera_info.usb_type_descriptor, "3.1")
    dev.register_info(rs.camera_info.product_line, "T200")
    dev.register_info(rs.camera_info.product_id, "0B37")
    rec = rs.recorder(path, dev)
    sensor.open(prof)
    sensor.start(lambda f: None)
    skipped = [100, 101, 102]
    truth = []
    t0 = 987_654.0
    for n in range(1, 2 * args.frames * 200 // 30 + 1):
        if n in skipped:
            continue
        ts = t0 + (n - 1) * 5.0
        p = rs.pose()
        tr = [0.01 * n, -0.002 * n, 0.0005 * n]
        vel = [0.3, -0.06, 0.015]
        acc = [0.0, 0.0, 0.01 * (n % 7)]

        a = 0.001 * n
        rot = [0.0, 0.0, math.sin(a / 2), math.cos(a / 2)]
        av = [0.0, 0.0, 0.2]
        tc, mc = [3, 3, 2, 1, 0][n % 5], [3, 2, 1, 0][n % 4]
        v = rs.vector(); v.x, v.y, v.z = tr; p.translation = v
        v = rs.vector(); v.x, v.y, v.z = vel; p.velocity = v
        v = rs.vector(); v.x, v.y, v.z = acc; p.acceleration = v
        q = rs.quaternion(); q.x, q.y, q.z, q.w = rot; p.rotation = q
        v = rs.vector(); v.x, v.y, v.z = av; p.angular_velocity = v
        v = rs.vector(); v.x, v.y, v.z = 0.0, 0.0, 0.0; p.angular_acceleration = v
        p.tracker_confidence, p.mapper_confidence = tc, mc
        f = rs.software_pose_frame()
        f.data = p
        f.timestamp, f.domain, f.frame_number = ts, rs.timestamp_domain.hardware_clock, n
        f.profile = prof.as_pose_stream_profile()
        sensor.on_pose_frame(f)
        truth.append({"frame_number": n, "timestamp_ms": ts, "translation": tr, "velocity": vel, "rotation_xyzw": rot,
                      "angular_velocity": av, "tracker_confidence": tc, "mapper_confidence": mc})
    sensor.stop()
    sensor.close()
    del rec
    del dev
    gc.collect()
    return {"kind": "t265", "serial": "925122110001", "firmware": "0.2.0.951", "usb_type": "3.1", "domain": "hardware_clock",
            "skipped": {"pose": skipped}, "poses": truth}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--cameras", type=int, default=3)
    ap.add_argument("--no-pose", action="store_true")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    truth = {"pattern": PATTERN, "writer": "pyrealsense2 " + rs.__file__, "bags": {}}
    for ci, cam in enumerate(CAMERAS[: args.cameras]):
        path = os.path.join(args.out, cam["name"] + ".bag")
        truth["bags"][cam["name"]] = write_camera(path, cam, args, ci)
    if not args.no_pose:
        truth["bags"]["t265"] = write_pose(os.path.join(args.out, "t265.bag"), args)
    with open(os.path.join(args.out, "truth.json"), "w") as f:
        json.dump(truth, f, indent=1)


if __name__ == "__main__":
    main()
