"""`sensorbox map` against a baseline binary on the same session, one core, alternating runs.

Usage: python3 examples/map_speed.py BASELINE_BIN CANDIDATE_BIN SESSION [--reps N] [--poses eif]
       [--work DIR]

Each repetition runs the baseline, then the candidate (`taskset -c 0`, `RAYON_NUM_THREADS=1`),
each writing its map into its own folder under DIR, and records the wall time and the CPU time
(user + system, from the child's rusage). It then compares the two `map.ply` files (asked for
with `--ply` from a binary whose default is `map.copc.laz`): voxel counts
within 0.5 % and, over the voxels both hold (same 1 cm index), the centroid differences. Prints
medians and ratios; exits 1 when the maps differ beyond those bounds (issue 18, item 3: "same
voxels within 0.5 %, centroids within 1 mm"). Needs numpy.
"""
import argparse, os, shutil, statistics, subprocess, sys, time

PLY_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "uchar": "u1", "uint8": "u1", "char": "i1",
             "ushort": "<u2", "short": "<i2", "uint": "<u4", "int": "<i4"}


def read_ply_xyz(path):
    import numpy as np  # here, so that examples/map_files.py can share the arguments without it
    with open(path, "rb") as f:
        header = []
        while True:
            line = f.readline().decode("ascii").strip()
            header.append(line)
            if line == "end_header":
                break
        assert "format binary_little_endian 1.0" in header, f"{path}: not a binary little-endian PLY"
        n, fields, in_vertex = 0, [], False
        for line in header:
            parts = line.split()
            if parts[:2] == ["element", "vertex"]:
                n, in_vertex = int(parts[2]), True
            elif parts[:1] == ["element"]:
                in_vertex = False
            elif parts[:1] == ["property"] and in_vertex:
                fields.append((parts[2], PLY_TYPES[parts[1]]))
        data = np.fromfile(f, dtype=np.dtype(fields), count=n)
    return np.stack([data["x"], data["y"], data["z"]], 1).astype(np.float64)


def run(binary, session, out, poses):
    shutil.rmtree(out, ignore_errors=True)
    env = dict(os.environ, RAYON_NUM_THREADS="1", RUST_LOG="warn")
    helptext = subprocess.run([binary, "map", "--help"], capture_output=True, text=True).stdout
    ply = ["--ply"] if "--ply" in helptext else []
    t = time.perf_counter()
    p = subprocess.Popen(["taskset", "-c", "0", binary, "map", session, "--out", out, "--poses", poses] + ply, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t
    err = p.stderr.read().decode(errors="replace")
    if status != 0:
        sys.exit(f"{binary} map failed (status {status}):\n{err}")
    return wall, usage.ru_utime + usage.ru_stime


def compare(a_path, b_path, voxel=0.01):
    import numpy as np
    a, b = read_ply_xyz(a_path), read_ply_xyz(b_path)
    ka = {tuple(k): i for i, k in enumerate(np.floor(a / voxel).astype(np.int64))}
    kb = np.floor(b / voxel).astype(np.int64)
    ib = [i for i, k in enumerate(map(tuple, kb)) if k in ka]
    ia = [ka[tuple(kb[i])] for i in ib]
    d = np.linalg.norm(a[ia] - b[ib], axis=1)
    return len(a), len(b), len(ib), float(np.percentile(d, 99)) if len(d) else 0.0, float(d.max()) if len(d) else 0.0


def baseline_candidate_parser(work):
    """The arguments of a baseline-against-candidate run of `sensorbox map` (also map_files.py)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("baseline")
    ap.add_argument("candidate")
    ap.add_argument("session")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--poses", default="eif")
    ap.add_argument("--work", default=work)
    return ap


def main():
    args = baseline_candidate_parser("/tmp/map_speed").parse_args()
    os.makedirs(args.work, exist_ok=True)
    times = {"baseline": [], "candidate": []}
    for rep in range(args.reps):
        for name, binary in (("baseline", args.baseline), ("candidate", args.candidate)):
            wall, cpu = run(binary, args.session, os.path.join(args.work, name), args.poses)
            times[name].append((wall, cpu))
            print(f"rep {rep + 1} {name}: {wall:.2f} s wall, {cpu:.2f} s CPU", flush=True)
    med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in times.items()}
    print(f"median wall: baseline {med['baseline'][0]:.2f} s, candidate {med['candidate'][0]:.2f} s, "
          f"speed-up {med['baseline'][0] / med['candidate'][0]:.2f}x")
    print(f"median CPU:  baseline {med['baseline'][1]:.2f} s, candidate {med['candidate'][1]:.2f} s, "
          f"speed-up {med['baseline'][1] / med['candidate'][1]:.2f}x")
    na, nb, both, p99, worst = compare(os.path.join(args.work, "baseline", "map.ply"), os.path.join(args.work, "candidate", "map.ply"))
    rel = abs(nb - na) / na
    print(f"voxels: baseline {na}, candidate {nb} ({100 * rel:.3f} % apart), {both} in both; "
          f"centroid difference over those p99 {p99 * 1e3:.3f} mm, max {worst * 1e3:.3f} mm")
    if rel > 0.005 or worst > 0.001:
        sys.exit("the maps differ beyond 0.5 % of voxels or 1 mm of a centroid")


if __name__ == "__main__":
    main()
