#!/usr/bin/env python3
"""How good the labels' rotation (and scale) are, and whether the adapter input carries the rotation.

Evaluation only: reads the simulator's ground truth (tag corners) from the raw dataset, which nothing in
training or control may read. For every valid labeled frame it fits the least-squares similarity that
maps the goal's tag corners onto the frame's (the evaluator's view of the target's in-plane motion) and
compares its rotation and log scale with the label's Δθ and Δlog s. A quarter-turn error (the tracker
locked onto a four-sided target a quarter or a half turn off) is a frame whose rotation error exceeds 45°.

It also reads the rotation off the adapter input's mask channel alone (channel 32 of the 33×32×32 input,
current against the goal's): the angle difference of the mask's 2nd and 4th angular moments about its
centroid, in pixel units (cells are W/32 × H/32 px). That tells whether the model's input holds the
rotation that the labels ask for, split by whether the mask touches the frame's edge (then it is the
board cut off there, and its moments no longer turn with the board alone).

  /usr/bin/python3 tests/bench/rotation_labels.py RAW.h5 FEATURES.h5 [--split train|val|test|all]
"""
import argparse
import sys

import h5py
import numpy as np


def similarity(goal, current):
    """Least-squares similarity goal corners (4,2) -> current corners (4,2): (rotation rad, log scale)."""
    g = goal - goal.mean(0)
    c = current - current.mean(0)
    a = np.sum(g[:, 0] * c[:, 0] + g[:, 1] * c[:, 1])
    b = np.sum(g[:, 0] * c[:, 1] - g[:, 1] * c[:, 0])
    return np.arctan2(b, a), np.log(np.hypot(a, b) / np.sum(g * g))


def wrap(x):
    return np.angle(np.exp(1j * x))


def mask_angles(mask, cell_w, cell_h):
    """2nd- and 4th-moment orientation (rad) of a (32,32) coverage mask about its centroid."""
    yy, xx = np.mgrid[0:mask.shape[0], 0:mask.shape[1]]
    x, y = (xx + 0.5) * cell_w, (yy + 0.5) * cell_h
    w = mask.astype(np.float64)
    s = w.sum()
    if s <= 0:
        return np.nan, np.nan
    z = (x - (w * x).sum() / s) + 1j * (y - (w * y).sum() / s)
    return np.angle((w * z ** 2).sum()) / 2, np.angle((w * z ** 4).sum()) / 4


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("raw")
    ap.add_argument("features")
    ap.add_argument("--split", default="all", choices=["train", "val", "test", "all"])
    args = ap.parse_args()
    try:
        raw, feat = h5py.File(args.raw, "r"), h5py.File(args.features, "r")
    except OSError as e:
        sys.exit(f"rotation_labels: {e}")
    splits = ["train", "val", "test"] if args.split == "all" else [args.split]
    width = int(feat.attrs.get("frame_width", 640))
    height = int(feat.attrs.get("frame_height", 480))
    cell_w, cell_h = width / 32.0, height / 32.0

    truth_rot, label_rot, truth_scale, label_scale, mask2, mask4, cut = [], [], [], [], [], [], []
    trajectories = flipped_trajectories = 0
    for split in splits:
        for index in feat["split/" + split][:]:
            key = "trajectories/%06d" % index
            e = feat[key + "/e"][:]
            valid = feat[key + "/valid"][:].astype(bool)
            corners = raw[key + "/ground_truth/tag_corners"][:].reshape(-1, 4, 2)
            goal = raw[key + "/ground_truth/goal_tag_corners"][:].reshape(4, 2)
            ok = valid & np.all(np.isfinite(corners.reshape(len(corners), -1)), 1)
            g2, g4 = mask_angles(feat[key + "/goal_input"][32], cell_w, cell_h)
            masks = feat[key + "/inputs"][:, 32]  # one read per trajectory
            flipped = False
            for t in np.nonzero(ok)[0]:
                rot, scale = similarity(goal, corners[t])
                truth_rot.append(rot)
                truth_scale.append(scale)
                label_rot.append(e[t, 3])
                label_scale.append(e[t, 2])
                c2, c4 = mask_angles(masks[t], cell_w, cell_h)
                mask2.append(wrap(2 * (c2 - g2)) / 2)
                mask4.append(wrap(4 * (c4 - g4)) / 4)
                m = masks[t]
                cut.append(bool(m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any()))  # at the edge
                flipped |= abs(wrap(e[t, 3] - rot)) > np.pi / 4
            trajectories += 1
            flipped_trajectories += flipped
    T, L = np.array(truth_rot), np.array(label_rot)
    err = np.degrees(np.abs(wrap(L - T)))
    quarter = err > 45
    deg = np.degrees(np.abs(T))

    print(f"# Rotation and scale labels against the tag corners ({', '.join(splits)}; {trajectories} "
          f"trajectories, {len(T)} valid frames with the tag in view)\n")
    print("| true \\|Δθ\\| (deg) | frames | label error median (deg) | mean | p90 | quarter-turn errors |")
    print("|---|---:|---:|---:|---:|---:|")
    for lo, hi in [(0, 2), (2, 5), (5, 10), (10, 20), (20, 40), (40, 180)]:
        m = (deg >= lo) & (deg < hi)
        if m.any():
            print(f"| {lo}–{hi} | {m.sum()} | {np.median(err[m]):.2f} | {err[m].mean():.2f} | "
                  f"{np.percentile(err[m], 90):.2f} | {100 * quarter[m].mean():.1f} % |")
    print(f"| all | {len(T)} | {np.median(err):.2f} | {err.mean():.2f} | {np.percentile(err, 90):.2f} | "
          f"{100 * quarter.mean():.1f} % |")
    print(f"\nTrajectories with a quarter-turn error: {flipped_trajectories} of {trajectories}. "
          f"Without those frames the mean rotation error is {err[~quarter].mean():.2f}°.")
    S, LS = np.array(truth_scale), np.array(label_scale)
    print(f"Scale: |Δlog s| label error median {np.median(np.abs(LS - S)):.4f}, mean "
          f"{np.abs(LS - S).mean():.4f} (label std {LS.std():.4f}, correlation {np.corrcoef(LS, S)[0, 1]:.3f}).")
    print("\nRotation read off the adapter input's mask channel alone (current vs goal), against the label:\n")
    C = np.array(cut)
    print("| mask moment | median error (deg) | mean | median on frames without quarter-turn errors | "
          f"mean, mask inside the frame ({100 * (~C).mean():.0f} %) | mean, mask cut by its edge |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, p in [("2nd (ellipse axis)", np.array(mask2)), ("4th (four-fold)", np.array(mask4))]:
        e_mask = np.degrees(np.abs(wrap(p - L)))
        good = np.isfinite(e_mask)
        print(f"| {name} | {np.median(e_mask[good]):.2f} | {e_mask[good].mean():.2f} | "
              f"{np.median(e_mask[good & ~quarter]):.2f} | {e_mask[good & ~C].mean():.2f} | "
              f"{e_mask[good & C].mean():.2f} |")


if __name__ == "__main__":
    try:
        main()
    except KeyError as e:  # a dataset without the expected group or field
        sys.exit(f"rotation_labels: missing in the raw or feature file: {e}")
