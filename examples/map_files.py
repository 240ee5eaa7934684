"""Map file bytes, time and peak memory of `sensorbox map` against a baseline binary on the same
session, alternating runs.

Usage: python3 examples/map_files.py BASELINE_BIN CANDIDATE_BIN SESSION [--reps N] [--poses eif]
       [--work DIR] [--candidate-args "--las --ply"]

Each repetition runs the baseline, then the candidate (its default outputs, then, when
`--candidate-args` is given, the candidate with those arguments), each under `/usr/bin/time -v`
writing its map into its own folder under DIR, and records the wall time, the peak RSS and the
bytes of every `map.*` point file (map.copc.laz, map.las, map.ply, map.pcd). Prints medians and
the ratios to the baseline (issue 18, item 7: map files <= 0.3 of the baseline's bytes).
"""
import os, re, shutil, statistics, subprocess, sys

from map_speed import baseline_candidate_parser

POINT_FILES = ("map.copc.laz", "map.las", "map.ply", "map.pcd")


def run(binary, session, out, poses, extra):
    shutil.rmtree(out, ignore_errors=True)
    env = dict(os.environ, RUST_LOG="warn")
    cmd = ["/usr/bin/time", "-v", binary, "map", session, "--out", out, "--poses", poses] + extra
    p = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{p.stderr}")
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (?:(\d+):)?(\d+):([\d.]+)", p.stderr)
    h, m, s = wall.groups()
    rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr).group(1))
    files = {f: os.path.getsize(os.path.join(out, f)) for f in POINT_FILES if os.path.exists(os.path.join(out, f))}
    return int(h or 0) * 3600 + int(m) * 60 + float(s), rss * 1024, files


def main():
    ap = baseline_candidate_parser("/tmp/map_files")
    ap.add_argument("--candidate-args", default="")
    args = ap.parse_args()
    os.makedirs(args.work, exist_ok=True)
    variants = [("baseline", args.baseline, []), ("candidate", args.candidate, [])]
    if args.candidate_args:
        variants.append((f"candidate {args.candidate_args}", args.candidate, args.candidate_args.split()))
    results = {name: [] for name, _, _ in variants}
    for rep in range(args.reps):
        for i, (name, binary, extra) in enumerate(variants):
            wall, rss, files = run(binary, args.session, os.path.join(args.work, f"v{i}"), args.poses, extra)
            results[name].append((wall, rss, files))
            print(f"rep {rep + 1} {name}: {wall:.2f} s wall, peak RSS {rss / 2**20:.0f} MiB, "
                  + ", ".join(f"{f} {b / 1e6:.1f} MB" for f, b in files.items()), flush=True)
    base_wall = statistics.median(w for w, _, _ in results["baseline"])
    base_rss = statistics.median(r for _, r, _ in results["baseline"])
    base_bytes = sum(results["baseline"][-1][2].values())
    for name, _, _ in variants:
        wall = statistics.median(w for w, _, _ in results[name])
        rss = statistics.median(r for _, r, _ in results[name])
        files = results[name][-1][2]
        total = sum(files.values())
        print(f"{name}: median {wall:.2f} s wall ({wall / base_wall:.2f} of the baseline), peak RSS "
              f"{rss / 2**20:.0f} MiB ({rss / base_rss:.2f}), point files {total / 1e6:.1f} MB "
              f"({total / base_bytes:.3f} of the baseline's {base_bytes / 1e6:.1f} MB): "
              + ", ".join(f"{f} {b / 1e6:.1f} MB ({b / base_bytes:.3f})" for f, b in files.items()))


if __name__ == "__main__":
    main()
