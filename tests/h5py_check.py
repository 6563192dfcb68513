#!/usr/bin/env python3
"""Cross-checks a wmvs raw dataset file against the layout in data/README.md, using h5py only.

usage: h5py_check.py FILE N_TRAJECTORIES N_WITH_GROUND_TRUTH
Exits 0 and prints "h5py_check: OK ..." when the layout matches; otherwise prints what is wrong, exits 1.
"""
import json
import sys

import h5py
import numpy as np

JPEG = bytes([0xFF, 0xD8, 0xFF])
PNG = b"\x89PNG\r\n\x1a\n"


def fail(msg):
    print("h5py_check: FAIL: " + msg)
    sys.exit(1)


def expect(cond, msg):
    if not cond:
        fail(msg)


def attr_str(obj, name):
    v = obj.attrs[name]
    return v.decode() if isinstance(v, bytes) else str(v)


def check_shape(ds, shape, dtype, where):
    expect(ds.shape == shape, f"{where} has shape {ds.shape}, expected {shape}")
    expect(ds.dtype == dtype, f"{where} has dtype {ds.dtype}, expected {dtype}")


def check_blob(ds, magic, encoding, where):
    expect(ds.ndim == 1 and ds.dtype == np.uint8, f"{where}: expected 1-D uint8, got {ds.shape} {ds.dtype}")
    expect(bytes(ds[: len(magic)]) == magic, f"{where} does not start with the {encoding} magic number")
    expect(attr_str(ds, "encoding") == encoding.lower(), f"{where}: encoding attr is not {encoding.lower()}")


def check_vlen(ds, T, magic, encoding, where):
    expect(ds.shape == (T,), f"{where} has shape {ds.shape}, expected ({T},)")
    base = h5py.check_vlen_dtype(ds.dtype)
    expect(base == np.uint8, f"{where} is not a VLEN uint8 dataset (dtype {ds.dtype})")
    for i in range(T):
        item = ds[i]
        expect(item.dtype == np.uint8 and bytes(item[: len(magic)]) == magic,
               f"{where}[{i}] does not start with the {encoding} magic number")
    expect(attr_str(ds, "encoding") == encoding.lower(), f"{where}: encoding attr is not {encoding.lower()}")


def main():
    if len(sys.argv) != 4:
        fail(__doc__)
    path, n_expected, gt_expected = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    with h5py.File(path, "r") as f:
        expect(attr_str(f, "format") == "wmvs-raw", "root attr format is not wmvs-raw")
        expect(int(f.attrs["version"]) == 1, "root attr version is not 1")
        attr_str(f, "source")
        json.loads(attr_str(f, "config_json"))
        expect(int(f.attrs["planned"]) >= 0, "root attr planned is negative")
        expect(float(f.attrs["frame_rate"]) > 0, "root attr frame_rate is not positive")

        trajs = f["trajectories"]
        names = sorted(trajs.keys())
        expect(names == [f"{i:06d}" for i in range(n_expected)],
               f"/trajectories holds {names}, expected 000000..{n_expected - 1:06d}")

        split = f["split"]
        int(split.attrs["seed"])
        seen = []
        for part in ("train", "val", "test"):
            check_shape(split[part], split[part].shape, np.int64, f"/split/{part}")
            expect(split[part].ndim == 1, f"/split/{part} is not 1-D")
            seen += list(split[part][()])
        expect(sorted(seen) == list(range(n_expected)), "/split partitions do not cover 0..n-1 exactly once")

        n_gt = 0
        for name in names:
            g = trajs[name]
            where = f"/trajectories/{name}"
            expect(int(g.attrs["complete"]) == 1, f"{where}: complete attr is not 1")
            T = int(g.attrs["frames"])
            expect(T > 0, f"{where}: frames attr is {T}")
            check_blob(g["goal_rgb"], JPEG, "JPEG", where + "/goal_rgb")
            check_blob(g["initial_rgb"], JPEG, "JPEG", where + "/initial_rgb")
            expect(0 < int(g["goal_rgb"].attrs["quality"]) <= 100, f"{where}/goal_rgb: bad quality attr")
            check_vlen(g["frames"], T, JPEG, "JPEG", where + "/frames")
            for k in ("t", "dt"):
                check_shape(g[k], (T,), np.float64, f"{where}/{k}")
            for k in ("q", "dq"):
                check_shape(g[k], (T, 7), np.float64, f"{where}/{k}")
            expect(g["t"][0] == 0.0 and np.all(np.diff(g["t"][()]) > 0), f"{where}/t does not start at 0 and increase")
            if "ground_truth" not in g:
                continue
            n_gt += 1
            gt = g["ground_truth"]
            gw = where + "/ground_truth"
            expect(int(gt.attrs["evaluation_only"]) == 1, f"{gw}: evaluation_only attr is not 1")
            expect("never a model input" in attr_str(gt, "note"), f"{gw}: note attr is missing the warning")
            for k, shape in (("goal_q", (7,)), ("initial_q", (7,)), ("goal_tag_corners", (8,)),
                             ("initial_tag_corners", (8,)), ("tag_corners", (T, 8)), ("goal_tcp_pose", (7,)),
                             ("initial_tcp_pose", (7,)), ("tcp_pose", (T, 7))):
                check_shape(gt[k], shape, np.float64, f"{gw}/{k}")
            for k in ("goal_mask", "initial_mask", "goal_depth", "initial_depth"):
                check_blob(gt[k], PNG, "PNG", f"{gw}/{k}")
            expect(attr_str(gt["goal_depth"], "unit") == "mm", f"{gw}/goal_depth: unit attr is not mm")
            check_vlen(gt["masks"], T, PNG, "PNG", gw + "/masks")
        expect(n_gt == gt_expected, f"{n_gt} trajectories have ground truth, expected {gt_expected}")
    print(f"h5py_check: OK {path}: {n_expected} trajectories, {n_gt} with ground truth")


if __name__ == "__main__":
    main()
