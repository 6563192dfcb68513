#!/usr/bin/env python3
"""Cross-checks a wmvs feature file against the layout in data/README.md, using h5py and numpy only.

usage: h5py_features_check.py FILE N_TRAJECTORIES
Exits 0 and prints "h5py_features_check: OK ..." when the layout matches; otherwise says what is wrong, exits 1.
"""
import sys

import h5py
import numpy as np


def fail(msg):
    print("h5py_features_check: FAIL: " + msg)
    sys.exit(1)


def main():
    path, n = sys.argv[1], int(sys.argv[2])
    with h5py.File(path, "r") as f:
        fmt = f.attrs["format"]
        fmt = fmt.decode() if isinstance(fmt, bytes) else str(fmt)
        if fmt != "wmvs-features" or int(f.attrs["version"]) != 1:
            fail("format/version attributes")
        dim = int(f.attrs["backbone_dim"])
        if f["channel_map/components"].shape != (32, dim) or f["channel_map/mean"].shape != (dim,):
            fail("channel map shapes")
        comp = f["channel_map/components"][()].astype(np.float64)
        if not np.allclose(comp @ comp.T, np.eye(32), atol=1e-4):
            fail("channel map rows are not orthonormal")
        sigma = f["sigma"][()]
        if sigma.shape != (4,) or not np.all(sigma > 0):
            fail("sigma")
        if f["intrinsics"].shape != (4,):
            fail("intrinsics")
        if int(f.attrs["frame_width"]) <= 0 or int(f.attrs["frame_height"]) <= 0:
            fail("frame size attributes")
        for part in ("train", "val", "test"):
            f["split/" + part][()]
        trajs = f["trajectories"]
        if len(trajs) != n:
            fail("expected %d trajectories, found %d" % (n, len(trajs)))
        frames = 0
        for name in trajs:
            g = trajs[name]
            t = int(g.attrs["frames"])
            if int(g.attrs["complete"]) != 1:
                fail(name + " incomplete")
            x = g["inputs"]
            if x.dtype != np.float16 or x.shape != (t, 33, 32, 32):
                fail("%s/inputs is %s %s, expected float16 (%d,33,32,32)" % (name, x.dtype, x.shape, t))
            v = x[()]
            if not np.all(np.isfinite(v)):
                fail(name + "/inputs has non-finite values")
            mask = v[:, 32]
            if mask.min() < 0 or mask.max() > 1:
                fail(name + ": mask channel outside [0, 1]")
            if g["goal_input"].shape != (33, 32, 32) or g["goal_input"].dtype != np.float16:
                fail(name + "/goal_input")
            for key, shape in (("e", (t, 4)), ("valid", (t,)), ("matches", (t,)), ("inliers", (t,)),
                               ("reassociated", (t,)), ("warp", (t, 3, 3)), ("t", (t,)), ("dt", (t,)),
                               ("q", (t, 7)), ("dq", (t, 7)), ("goal_reference", (2,))):
                if g[key].shape != shape:
                    fail("%s/%s has shape %s, expected %s" % (name, key, g[key].shape, shape))
            e, valid = g["e"][()], g["valid"][()]
            if np.any(e[valid == 0] != 0):
                fail(name + ": invalid frames must carry e = 0")
            if g["goal_mask"][()][:8].tobytes() != b"\x89PNG\r\n\x1a\n":
                fail(name + "/goal_mask is not a PNG")
            frames += t
    print("h5py_features_check: OK %d trajectories, %d frames" % (n, frames))


if __name__ == "__main__":
    main()
