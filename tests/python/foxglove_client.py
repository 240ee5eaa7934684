#!/usr/bin/env python3
"""A client of the daemon's Foxglove server speaking foxglove.websocket.v1 (the `websockets`
package): checks serverInfo and advertise, subscribes to every channel, receives messageData
frames for a while and decodes every payload with mcap-ros2-support's own CDR decoder built
from the schema the server advertised (independent of the daemon's code).

Optionally `--slow N` more clients subscribe to everything and never read (their socket
fills: a slow viewer), and `--many N` more read everything: the daemon must not lose a
recording sample over them (the Rust test checks the session's drop counters).

usage: foxglove_client.py ws://127.0.0.1:8765 [--seconds 8] [--slow 0] [--many 0] [--image-width 320]
Prints one JSON object (per topic: messages, decoded) and exits 1 with the problems found.
"""
import argparse, asyncio, json, math, struct, sys, time

import websockets
from mcap_ros2._dynamic import generate_dynamic

SUBPROTOCOL = "foxglove.websocket.v1"


async def handshake(url):
    ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None, max_queue=16, ping_interval=None)
    if ws.subprotocol != SUBPROTOCOL:
        raise RuntimeError(f"server chose subprotocol {ws.subprotocol!r}")
    info = json.loads(await ws.recv())
    if info.get("op") != "serverInfo":
        raise RuntimeError(f"first message is not serverInfo: {info}")
    channels = {}
    # The first advertise comes right after serverInfo; devices opening later add more.
    adv = json.loads(await ws.recv())
    if adv.get("op") != "advertise":
        raise RuntimeError(f"second message is not advertise: {adv}")
    for c in adv["channels"]:
        channels[c["id"]] = c
    return ws, info, channels


async def subscribe_all(ws, channels):
    subs = {}
    for i, cid in enumerate(sorted(channels)):
        subs[i + 100] = cid
    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": s, "channelId": c} for s, c in subs.items()]}))
    return subs


def check(topic, schema, msg, image_width, problems):
    if schema == "sensor_msgs/msg/Image":
        if msg.width > image_width or msg.width == 0:
            problems.append(f"{topic}: width {msg.width}, wanted 1..{image_width}")
        if len(msg.data) != msg.step * msg.height:
            problems.append(f"{topic}: {len(msg.data)} bytes for step {msg.step} x height {msg.height}")
    elif schema == "sensor_msgs/msg/Imu":
        g = math.sqrt(sum(v * v for v in (msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z)))
        if not 8.0 < g < 11.5:
            problems.append(f"{topic}: |a| = {g:.2f} m/s^2, not about gravity")
    elif schema == "sensor_msgs/msg/NavSatFix":
        if not (-90 <= msg.latitude <= 90 and -180 <= msg.longitude <= 180):
            problems.append(f"{topic}: lat/lon {msg.latitude}, {msg.longitude}")
    elif schema == "tf2_msgs/msg/TFMessage":
        if not msg.transforms:
            problems.append(f"{topic}: no transforms")
    elif schema == "sensor_msgs/msg/CameraInfo":
        if msg.width > image_width:
            problems.append(f"{topic}: camera_info width {msg.width} not scaled to the images")


async def reader(url, seconds, image_width):
    ws, info, channels = await handshake(url)
    subs = await subscribe_all(ws, channels)
    decoders = {}
    counts, decoded, problems = {}, {}, []
    first_ts = {}
    started = time.time()
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        try:
            m = await asyncio.wait_for(ws.recv(), timeout=max(0.05, t_end - time.monotonic()))
        except asyncio.TimeoutError:
            break
        if isinstance(m, str):
            op = json.loads(m)
            if op.get("op") == "advertise":
                for c in op["channels"]:
                    channels[c["id"]] = c
                    sid = max(subs, default=99) + 1
                    subs[sid] = c["id"]
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sid, "channelId": c["id"]}]}))
            elif op.get("op") == "status" and op.get("level", 0) >= 2:
                problems.append(f"server status: {op}")
            continue
        if len(m) < 13 or m[0] != 1:
            problems.append(f"binary message with opcode {m[0] if m else None}, {len(m)} bytes")
            continue
        sub, ts = struct.unpack_from("<IQ", m, 1)
        if sub not in subs:
            problems.append(f"message for unknown subscription {sub}")
            continue
        ch = channels[subs[sub]]
        topic, schema = ch["topic"], ch["schemaName"]
        if ch["encoding"] != "cdr" or ch["schemaEncoding"] != "ros2msg":
            problems.append(f"{topic}: encoding {ch['encoding']}/{ch['schemaEncoding']}")
        counts[topic] = counts.get(topic, 0) + 1
        first_ts.setdefault(topic, ts)
        if schema not in decoders:
            decoders[schema] = generate_dynamic(schema, ch["schema"])[schema]
        try:
            msg = decoders[schema](m[13:])
        except Exception as e:  # a payload that does not decode with the advertised schema
            problems.append(f"{topic}: does not decode as {schema}: {e}")
            continue
        decoded[topic] = decoded.get(topic, 0) + 1
        check(topic, schema, msg, image_width, problems)
        # The receive time on the host clock: within this run (a busy client may read late).
        if not started - 5 <= ts / 1e9 <= time.time() + 1:
            problems.append(f"{topic}: timestamp {ts} is not a receive time of this run (started {started}, now {time.time()})")
    await ws.close()
    return {"server": info.get("name"), "channels": len(channels), "counts": counts, "decoded": decoded}, problems


async def slow_client(url, seconds):
    """Subscribes to everything and never reads: its socket and the server's queue fill."""
    ws, _, channels = await handshake(url)
    await subscribe_all(ws, channels)
    ws.transport.pause_reading()
    await asyncio.sleep(seconds)
    ws.transport.abort()


async def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--slow", type=int, default=0)
    ap.add_argument("--many", type=int, default=0)
    ap.add_argument("--image-width", type=int, default=320)
    ap.add_argument("--expect", default="/imu/data,/gnss/fix,/t265/odom/sample,/tf_static,/cam_front/color/image_raw,/cam_front/depth/image_rect_raw")
    a = ap.parse_args()
    tasks = [reader(a.url, a.seconds, a.image_width) for _ in range(1 + a.many)]
    tasks += [slow_client(a.url, a.seconds) for _ in range(a.slow)]
    results = await asyncio.gather(*tasks)
    summary, problems = results[0]
    for extra in results[1:1 + a.many]:
        _, p = extra
        problems += p
        if not extra[0]["decoded"]:
            problems.append("an extra reading client decoded nothing")
    for t in a.expect.split(","):
        if summary["decoded"].get(t, 0) == 0:
            problems.append(f"{t}: nothing received and decoded")
    summary["problems"] = problems[:20]
    print(json.dumps(summary))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main()))
