#!/usr/bin/env python3
"""Where a benchmark's time goes, by OpenMP parallel region.

Runs COMMAND with the omp_region_timer library preloaded, then prints a Markdown table of the parallel
regions (named by their outlined function, resolved with addr2line) with their time, and the time the
calling thread spent outside any region. Divide by --per (e.g. the number of steps the command ran,
warm-up included) to get per-step figures.

  tests/bench/region_profile.py --skip-ms 1500 --per-region adam_update_all -- \
      build/tests/bench_encoder --batches 64 --iters 70

With --skip-ms the regions of the first milliseconds (set-up, warm-up) are left out. --per-region NAME
divides by the calls of the region whose function name contains NAME (one that runs once per step, as the
optimizer's), --per by a fixed count.
"""
import argparse
import os
import re
import subprocess
import sys
import tempfile


def short(name, width):
    # The readable head of a demangled name: no namespaces of the engine, no parallel_for wrapper, no
    # parameter lists (for_pairs<float, attention_forward>, UnaryNode<GeluF>::backward, linear, ...).
    n = name.replace("(anonymous namespace)::", "").replace("wm::", "")
    n = re.sub(r"^void ", "", n)
    n = re.sub(r"^parallel_for<", "", n)
    n = n.split("(")[0]
    return n if len(n) <= width else n[: width - 1] + "…"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--per", type=float, default=1.0, help="divide times and counts by this (e.g. steps run)")
    ap.add_argument("--per-region", default=None, help="divide by the calls of the region whose name contains this")
    ap.add_argument("--skip-ms", type=float, default=0.0, help="leave out regions starting in the first ms")
    ap.add_argument("--top", type=int, default=20, help="rows to print (default 20)")
    ap.add_argument("--lib", default=None, help="path of libomp_region_timer.so (default: next to the command)")
    ap.add_argument("--width", type=int, default=110, help="characters of each function name (default 110)")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command to run")
    args = ap.parse_args()
    cmd = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not cmd:
        ap.error("no command given (put it after --)")
    if args.per <= 0:
        ap.error("--per must be positive")
    lib = args.lib or os.path.join(os.path.dirname(os.path.abspath(cmd[0])), "libomp_region_timer.so")
    if not os.path.exists(lib):
        sys.exit(f"region_profile: {lib} not found (build the benchmarks, or pass --lib)")
    with tempfile.NamedTemporaryFile(prefix="regions", suffix=".txt", delete=False) as out:
        out_path = out.name
    env = dict(os.environ, LD_PRELOAD=lib, OMP_REGION_TIMER_OUT=out_path, OMP_REGION_TIMER_SKIP_MS=str(args.skip_ms))
    rc = subprocess.run(cmd, env=env).returncode
    if rc != 0:
        sys.exit(f"region_profile: command exited with {rc}")
    rows, inside, span = [], 0.0, 0.0
    with open(out_path) as f:
        for line in f:
            parts = line.split()
            if parts[0] == "total":
                inside, span = float(parts[1]), float(parts[2])
            elif parts[0] == "region":
                rows.append((float(parts[3]), int(parts[4]), parts[1], parts[2]))
    os.unlink(out_path)
    rows.sort(reverse=True)
    names = {}
    for _, _, obj, off in rows:
        res = subprocess.run(["addr2line", "-f", "-C", "-e", obj, off], capture_output=True, text=True)
        names[(obj, off)] = res.stdout.split("\n")[0] if res.returncode == 0 else off
    per = args.per
    if args.per_region:
        match = [n for _, n, obj, off in rows if args.per_region in names[(obj, off)]]
        if not match:
            sys.exit(f"region_profile: no region's name contains '{args.per_region}'")
        per = float(match[0])
    unit = f"{args.per_region} call" if args.per_region else f"{per:g}"
    print(f"| parallel region (outlined function) | ms per {unit} | calls per {unit} |")
    print("|---|---:|---:|")
    for t, n, obj, off in rows[: args.top]:
        print(f"| `{short(names[(obj, off)], args.width)}` | {t / per * 1e3:.3f} | {n / per:.1f} |")
    rest = sum(r[0] for r in rows[args.top:])
    if rest > 0:
        print(f"| ({len(rows) - args.top} more regions) | {rest / per * 1e3:.3f} | |")
    print(f"| **all regions** | **{inside / per * 1e3:.3f}** | |")
    print(f"| calling thread alone, between the first and the last counted region | {(span - inside) / per * 1e3:.3f} | |")


if __name__ == "__main__":
    main()
