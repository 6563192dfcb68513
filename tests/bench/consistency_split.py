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

With --features (the feature file the model was trained on, for its sigma and the camera intrinsics) and
trial logs that carry the evaluator's tag corners, two more columns give the same Spearman for the tag's
own servo coordinate: the similarity that maps the goal's tag corners onto the current ones, as
[dx, dy, dlog s, dtheta] (centroid offset over f, log scale, wrapped rotation) in the model's sigma units,
through d(e) = sqrt(mean((e/sigma)^2)). That is what a learned error that were exactly the tag's error would
score: a ceiling set by the metric and the trajectories, not by the model. --components restricts that
d(e) to some of the four (e.g. 0,1 for the translation alone). Ground truth, evaluation only.

  tests/bench/consistency_split.py runs/demo/trials/stage2/trials [--factor 2] [--features FEATURES.h5]
      [--components 0,1,2,3]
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


def tag_servo_error(corners, goal, intrinsics):
    """[dx, dy, dlog s, dtheta] of the least-squares similarity goal corners -> current corners."""
    fx, fy = intrinsics[0], intrinsics[1]
    c = [complex(u, v) for u, v in corners]
    g = [complex(u, v) for u, v in goal]
    mc, mg = sum(c) / 4, sum(g) / 4
    a = sum((gi - mg).conjugate() * (ci - mc) for ci, gi in zip(c, g)) / sum(abs(gi - mg) ** 2 for gi in g)
    return [(mc.real - mg.real) / fx, (mc.imag - mg.imag) / fy, math.log(abs(a)), math.atan2(a.imag, a.real)]


def fmt(v):
    return "—" if v is None else f"{v:.3f}"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("trials_dir", help="folder holding the <k>.jsonl trial logs")
    ap.add_argument("--factor", type=float, default=2.0, help="settling starts within FACTOR x best E_corner")
    ap.add_argument("--features", help="feature file (sigma, intrinsics): adds the tag-error ceiling columns")
    ap.add_argument("--components", default="0,1,2,3", help="components of the tag's d(e): dx, dy, dlog s, dtheta")
    args = ap.parse_args()
    try:
        components = [int(c) for c in args.components.split(",")]
        if not components or any(c not in range(4) for c in components):
            raise ValueError
    except ValueError:
        sys.exit(f"consistency_split: --components {args.components!r}: expected indices 0-3, e.g. 0,1")
    sigma = intrinsics = None
    if args.features:
        import h5py
        with h5py.File(args.features, "r") as f:
            sigma, intrinsics = [float(x) for x in f["sigma"][:]], [float(x) for x in f["intrinsics"][:]]
    paths = glob.glob(os.path.join(args.trials_dir, "*.jsonl"))
    if not paths:
        sys.exit(f"consistency_split: no *.jsonl trial logs in {args.trials_dir}")
    paths.sort(key=lambda p: int(os.path.basename(p).split(".")[0]))
    ceiling_head = " tag d(e): rho whole | rho settling |" if sigma else ""
    print("| trial | frames | approach | settling | rho whole | rho approach | rho settling |" + ceiling_head)
    print("|---:|---:|---:|---:|---:|---:|---:|" + ("---:|---:|" if sigma else ""))
    cols = {"whole": [], "approach": [], "settling": [], "tag whole": [], "tag settling": []}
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
        tag_whole = tag_settling = None
        goal = lines[-1].get("summary", {}).get("goal_corners")
        if sigma and goal and all(l.get("corners") for l in frames):
            dt = []
            for l in frames:
                e_tag = tag_servo_error(l["corners"], goal, intrinsics)
                dt.append(math.sqrt(sum((e_tag[c] / sigma[c]) ** 2 for c in components) / len(components)))
            dts = moving_average(dt)
            tag_whole = spearman(dts, es)
            tag_settling = spearman(dts[cut:], es[cut:]) if len(ds) - cut >= 3 else None
        for k, v in (("whole", whole), ("approach", approach), ("settling", settling), ("tag whole", tag_whole),
                     ("tag settling", tag_settling)):
            if v is not None:
                cols[k].append(v)
        print(f"| {os.path.basename(path).split('.')[0]} | {len(frames)} | {split} | {len(frames) - split} | "
              f"{fmt(whole)} | {fmt(approach)} | {fmt(settling)} |"
              + (f" {fmt(tag_whole)} | {fmt(tag_settling)} |" if sigma else ""))
    col_mean = lambda k: fmt(statistics.mean(cols[k]) if cols[k] else None)
    print(f"| **mean** | | | | **{col_mean('whole')}** | **{col_mean('approach')}** | **{col_mean('settling')}** |"
          + (f" **{col_mean('tag whole')}** | **{col_mean('tag settling')}** |" if sigma else ""))
    if settle_rms:
        mean = lambda rows, c: statistics.mean(r[c] for r in rows)
        print(f"\nSettling frames, mean over {len(settle_rms)} trials (sigma units):\n")
        print("| e^ component | dx | dy | dlog s | dtheta |")
        print("|---|---:|---:|---:|---:|")
        print("| RMS | " + " | ".join(f"{mean(settle_rms, c):.3f}" for c in range(4)) + " |")
        print("| mean frame-to-frame change | " + " | ".join(f"{mean(settle_step, c):.4f}" for c in range(4)) + " |")


if __name__ == "__main__":
    main()
