#!/usr/bin/env python3
"""Where the progress-consistency Spearman of a trial run is lost: approach vs. settling.

Reads the per-trial logs of `wmvs trials` (trials/<k>.jsonl) and, per trial, splits the frames with
corners at the first frame whose E_corner is within FACTOR times the trial's best E_corner: the approach
before it, the settling phase from it on. For the whole trial and for each part it prints the Spearman rho
between d(e^) and E_tag after the same 5-frame moving average (full windows, average ranks for ties) that
SPEC section 8 uses, so the "whole" column reproduces the report's per-trial values. A second table gives,
per component of the controller's e^ (sigma units), its RMS over the settling frames and its mean
frame-to-frame change there, averaged over the trials: which component sets the floor and the jitter of
d(e^) near the goal.

  tests/bench/consistency_split.py runs/demo/trials/stage2/trials [--factor 2]
"""
import argparse
import glob
import json
import math
import os
import statistics
import sys


def moving_average(x, k=5):
    return [sum(x[i:i + k]) / k for i in range(len(x) - k + 1)]


def average_ranks(x):
    order = sorted(range(len(x)), key=lambda i: x[i])
    ranks = [0.0] * len(x)
    i = 0
    while i < len(x):
        j = i
        while j + 1 < len(x) and x[order[j + 1]] == x[order[i]]:
            j += 1
        for k in range(i, j + 1):
            ranks[order[k]] = (i + j) / 2
        i = j + 1
    return ranks


def pearson(a, b):
    n = len(a)
    if n < 2:
        return None
    ma, mb = sum(a) / n, sum(b) / n
    sab = sum((x - ma) * (y - mb) for x, y in zip(a, b))
    sa = math.sqrt(sum((x - ma) ** 2 for x in a))
    sb = math.sqrt(sum((y - mb) ** 2 for y in b))
    return sab / (sa * sb) if sa > 0 and sb > 0 else None


def spearman(a, b):
    return pearson(average_ranks(a), average_ranks(b))


def fmt(v):
    return "—" if v is None else f"{v:.3f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("trials_dir", help="folder holding the <k>.jsonl trial logs")
    ap.add_argument("--factor", type=float, default=2.0, help="settling starts within FACTOR x best E_corner")
    args = ap.parse_args()
    paths = glob.glob(os.path.join(args.trials_dir, "*.jsonl"))
    if not paths:
        sys.exit(f"consistency_split: no *.jsonl trial logs in {args.trials_dir}")
    paths.sort(key=lambda p: int(os.path.basename(p).split(".")[0]))
    print("| trial | frames | approach | settling | rho whole | rho approach | rho settling |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    cols = {"whole": [], "approach": [], "settling": []}
    settle_rms, settle_step = [], []  # per trial: 4 components each
    for path in paths:
        with open(path) as f:
            lines = [json.loads(line) for line in f if line.strip()]
        frames = [l for l in lines if "summary" not in l and l.get("e_corner") is not None
                  and l.get("d_hat") is not None and math.isfinite(l["d_hat"])]
        if len(frames) < 6:
            continue
        d = [l["d_hat"] for l in frames]
        e = [l["e_tag"] for l in frames]
        ec = [l["e_corner"] for l in frames]
        split = next(i for i, v in enumerate(ec) if v <= args.factor * min(ec))
        ds, es = moving_average(d), moving_average(e)
        cut = min(split, len(ds))  # smoothed pair i covers frames i..i+4
        whole = spearman(ds, es)
        approach = spearman(ds[:cut], es[:cut]) if cut >= 3 else None
        settling = spearman(ds[cut:], es[cut:]) if len(ds) - cut >= 3 else None
        e_hat = [l.get("e_hat") for l in frames[split:]]
        if len(e_hat) >= 2 and all(isinstance(v, list) and len(v) == 4 for v in e_hat):
            settle_rms.append([math.sqrt(sum(v[c] ** 2 for v in e_hat) / len(e_hat)) for c in range(4)])
            settle_step.append([sum(abs(b[c] - a[c]) for a, b in zip(e_hat, e_hat[1:])) / (len(e_hat) - 1)
                                for c in range(4)])
        for k, v in (("whole", whole), ("approach", approach), ("settling", settling)):
            if v is not None:
                cols[k].append(v)
        print(f"| {os.path.basename(path).split('.')[0]} | {len(frames)} | {split} | {len(frames) - split} | "
              f"{fmt(whole)} | {fmt(approach)} | {fmt(settling)} |")
    print(f"| **mean** | | | | **{fmt(statistics.mean(cols['whole']) if cols['whole'] else None)}** | "
          f"**{fmt(statistics.mean(cols['approach']) if cols['approach'] else None)}** | "
          f"**{fmt(statistics.mean(cols['settling']) if cols['settling'] else None)}** |")
    if settle_rms:
        mean = lambda rows, c: statistics.mean(r[c] for r in rows)
        print(f"\nSettling frames, mean over {len(settle_rms)} trials (sigma units):\n")
        print("| e^ component | dx | dy | dlog s | dtheta |")
        print("|---|---:|---:|---:|---:|")
        print("| RMS | " + " | ".join(f"{mean(settle_rms, c):.3f}" for c in range(4)) + " |")
        print("| mean frame-to-frame change | " + " | ".join(f"{mean(settle_step, c):.4f}" for c in range(4)) + " |")


if __name__ == "__main__":
    main()
