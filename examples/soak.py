#!/usr/bin/env python3
"""Soak of the daemon on the simulated box (a benchmark, not part of CI): N minutes with a
start / split / stop cycle every minute, a client hammering the control socket and a console
viewer, then every session checked.

usage: python3 examples/soak.py [--minutes 30] [--profile small] [--exe PATH]   (after cargo build --release)

Each minute: start at 0 s, split at 20 s, stop at 40 s, idle until 60 s. The hammer sends
status, sessions and malformed lines as fast as the daemon answers (at nice 19, in this
process); the viewer does what the console page does (console_bench.Viewer). Resident memory
(VmRSS) and the daemon's major page faults (a thread waiting for a page read back from disk:
a memory-starved host stalls the producers so) are read every 10 s. At the end, for every
session: the manifest finished, every file finished, no queue drops, each device's source
drops equal to its streams' sequence gaps in the files, and only the simulated cameras dropping
at the source (their configured drops and frames not rendered in time), and the serial devices'
link counters (packets lost, UBX output lost, checksum errors, skipped bytes, overflow notices)
all zero. Exit 1 if any of that fails
or memory grew by 5 % or more from the end of minute 3 to the end.
"""
import argparse, json, os, socket, subprocess, sys, tempfile, threading, time, tomllib

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import console_bench  # noqa: E402  (beside this file)
import daemon_bench  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def hammer(sock, stop, counts):
    os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    lines = [b'{"cmd": "status"}\n', b'{"cmd": "sessions"}\n', b"{not json\n", b'{"cmd": "launch"}\n']
    k = 0
    while not stop.is_set():
        try:
            with socket.socket(socket.AF_UNIX) as s:
                s.settimeout(5)
                s.connect(sock)
                s.sendall(lines[k % len(lines)])
                s.shutdown(socket.SHUT_WR)
                while s.recv(65536):
                    pass
            counts["requests"] += 1
        except OSError:
            counts["errors"] += 1
        k += 1


def major_faults(pid):
    """The process's major page faults so far (/proc/PID/stat field 12, proc(5))."""
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[9])


def check_session(exe, d):
    """Problems with one session (empty list: complete, every drop counted)."""
    problems = []
    m = tomllib.load(open(os.path.join(d, "session.toml"), "rb"))
    if not m["session"].get("finished"):
        problems.append("manifest not finished")
    info = json.loads(subprocess.run([exe, "info", "--json", d], capture_output=True, text=True).stdout)
    problems += [f"{f['path']} not finished" for f in info["files"] if not f["finished"]]
    gaps = {s["topic"]: s["drops"] or 0 for s in info["streams"]}
    # A recorded stream whose drops info cannot count (no sequence numbers) is not "no drops".
    problems += [f"{t}: drops unknown" for t in m["streams"] for s in info["streams"] if s["topic"] == t and s["drops"] is None]
    camera_drops = 0
    for name, dev in m["devices"].items():
        if dev["drops_queue"]:
            problems.append(f"{name}: {dev['drops_queue']} queue drops")
        g = sum(gaps.get(t, 0) for t, s in m["streams"].items() if s["device"] == name)
        if dev["drops_source"] != g:
            problems.append(f"{name}: drops_source {dev['drops_source']} but {g} sequence gaps in the files")
        if dev["kind"] == "sim-d435":
            camera_drops += g
        elif g:
            problems.append(f"{name}: {g} samples dropped at the source")
        # The serial links' own counts (device transmit buffers, cut frames): nothing lost.
        link = dev.get("link", {})
        lost = {k: v for k, v in link.items() if k != "ubx_output_lost" and v}
        lost.update({k: v for k, v in link.get("ubx_output_lost", {}).items() if v})
        if lost:
            problems.append(f"{name}: serial link lost {lost}")
    return problems, camera_drops, sum(f["bytes"] for f in info["files"])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=int, default=30)
    ap.add_argument("--profile", default="small")
    ap.add_argument("--exe", default=os.path.join(ROOT, "target", "release", "sensorbox"))
    ap.add_argument("--dir", default=os.path.join(ROOT, "target", "bench-soak"))
    a = ap.parse_args()
    os.makedirs(a.dir, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=a.dir)
    port = console_bench.free_port()
    cfg = open(os.path.join(ROOT, "config", "sim.toml")).read().replace('profile = "small"', f'profile = "{a.profile}"')
    cfg = cfg.replace('bind = "127.0.0.1:8080"', f'bind = "127.0.0.1:{port}"', 1).replace('foxglove_bind = "127.0.0.1:8765"', 'foxglove_bind = ""', 1)
    cfg_path, sock = os.path.join(tmp, "box.toml"), os.path.join(tmp, "ctl.sock")
    open(cfg_path, "w").write(cfg)
    p = subprocess.Popen([a.exe, "daemon", "--config", cfg_path, "--socket", sock, "--data-root", tmp], env={**os.environ, "RUST_LOG": "error"})
    ctl = lambda *args: console_bench.ctl(a.exe, sock, *args)  # noqa: E731
    stop = threading.Event()
    counts = {"requests": 0, "errors": 0}
    rss = []
    sessions, failed_cmds = [], []
    try:
        daemon_bench.wait_streaming(lambda: ctl("status"))
        threading.Thread(target=hammer, args=(sock, stop, counts), daemon=True).start()
        viewer = console_bench.Viewer(port, stop, 3.0)
        viewer.start()
        t0 = time.time()
        for minute in range(a.minutes):
            for at, cmd in [(0, ("start", "--name", f"soak-{minute:02d}")), (20, ("split",)), (40, ("stop",))]:
                while time.time() < t0 + 60 * minute + at:
                    if int(time.time() - t0) % 10 == 0 and (not rss or time.time() - rss[-1][0] >= 9.5):
                        rss.append((time.time(), console_bench.proc_kib(p.pid, "VmRSS"), major_faults(p.pid)))
                    time.sleep(0.2)
                r = ctl(*cmd)
                if r.get("class") != "ACK":
                    failed_cmds.append((minute, cmd[0], r))
                elif cmd[0] == "stop":
                    sessions.append(r["dir"])
        while time.time() < t0 + 60 * a.minutes:
            time.sleep(0.5)
        rss.append((time.time(), console_bench.proc_kib(p.pid, "VmRSS"), major_faults(p.pid)))
        status = ctl("status")
    finally:
        stop.set()
        p.terminate()
        p.wait()
    bad = {}
    camera_drops, total_bytes = 0, 0
    for d in sessions:
        problems, cd, b = check_session(a.exe, d)
        camera_drops += cd
        total_bytes += b
        if problems:
            bad[d] = problems
    t_start = rss[0][0]
    after3 = next((kib for t, kib, _ in rss if t - t_start >= 180), rss[-1][1])
    # Major faults per minute of the run, to set beside the minutes whose sessions lost data.
    faults = {}
    for (_, _, f0), (t1, _, f1) in zip(rss, rss[1:]):
        minute = int((t1 - t_start) // 60)
        faults[minute] = faults.get(minute, 0) + f1 - f0
    growth = (rss[-1][1] - after3) / after3
    rendering = {d["name"]: d["rendering"] for d in status["devices"] if d.get("rendering")}
    print(f"soak, profile {a.profile}, {a.minutes} min: {len(sessions)} sessions of {a.minutes}, {total_bytes / 1e9:.2f} GB")
    print(f"  sessions with a problem: {len(bad)}; commands refused: {len(failed_cmds)}")
    for d, probs in bad.items():
        print(f"    {d}: {'; '.join(probs)}")
    for f in failed_cmds:
        print(f"    minute {f[0]} {f[1]}: {f[2]}")
    print(f"  camera frames dropped at the source (counted sequence gaps): {camera_drops}; cameras' own account since open: {rendering}")
    print(f"  control requests answered by the hammer: {counts['requests']} ({counts['errors']} connection errors); viewer responses {viewer.responses}, errors {viewer.errors}")
    worst = sorted(faults.items(), key=lambda kv: -kv[1])[:3]
    print(f"  major page faults of the daemon: {rss[-1][2] - rss[0][2]} in all; most in minutes {', '.join(f'{m} ({n})' for m, n in worst)}")
    print(f"  VmRSS: {rss[0][1] / 1024:.0f} MiB at the start, {after3 / 1024:.0f} MiB after 3 min, {rss[-1][1] / 1024:.0f} MiB at the end: growth {100 * growth:+.1f} % after the first 3 min")
    ok = not bad and not failed_cmds and len(sessions) == a.minutes and growth < 0.05
    print("PASS" if ok else "FAIL")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
