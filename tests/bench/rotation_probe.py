#!/usr/bin/env python3
"""Can a network learn a label component from the adapter inputs at all? A probe outside the engine.

Trains a small PyTorch CNN (3×3 convolutions 64-64-128 down to 8×8, then an MLP) on a feature file's
training split to regress one σ-normalized label component of a frame from that frame's 33×32×32 adapter
input and the goal's, and reports on the test split: MAE, median absolute error, and MAE over frames with
|label| below 20°/σθ (Δθ only), each next to the same figures for predicting the training median. `--siamese` runs
the world model's layout instead (one encoder for the frame and for the goal, a head on [a, b, a − b, a ⊙ b]);
`--channels mask` keeps only the mask channel. Only the labels (never ground truth) are read.

  /usr/bin/python3 tests/bench/rotation_probe.py FEATURES.h5 [--component 3] [--channels all|mask]
      [--epochs 20] [--siamese] [--trajectories N]
"""
import argparse
import time

import h5py
import numpy as np
import torch


def load(features, split, channels, limit):
    sigma = features["sigma"][:]
    X, G, gi, y = [], [], [], []
    for j, i in enumerate(features["split/" + split][:][:limit]):
        t = features["trajectories/%06d" % i]
        valid = t["valid"][:].astype(bool)
        X.append(t["inputs"][:, channels][valid])
        G.append(t["goal_input"][channels])
        gi.append(np.full(valid.sum(), j))
        y.append((t["e"][:] / sigma)[valid])
    return (torch.tensor(np.concatenate(X)), torch.tensor(np.stack(G)), torch.tensor(np.concatenate(gi)),
            torch.tensor(np.concatenate(y)).float())


def encoder(c_in, out):
    return torch.nn.Sequential(
        torch.nn.Conv2d(c_in, 64, 3, padding=1), torch.nn.GELU(),
        torch.nn.Conv2d(64, 64, 3, stride=2, padding=1), torch.nn.GELU(),
        torch.nn.Conv2d(64, 128, 3, stride=2, padding=1), torch.nn.GELU(),
        torch.nn.Flatten(), torch.nn.Linear(128 * 64, out))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("features")
    ap.add_argument("--component", type=int, default=3, choices=[0, 1, 2, 3])
    ap.add_argument("--channels", default="all", choices=["all", "mask"])
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--siamese", action="store_true")
    ap.add_argument("--trajectories", type=int, default=1 << 30, help="at most this many per split")
    args = ap.parse_args()
    torch.manual_seed(0)
    try:
        f = h5py.File(args.features, "r")
    except OSError as e:
        raise SystemExit(f"rotation_probe: {e}")
    sigma = f["sigma"][:]
    channels = slice(32, 33) if args.channels == "mask" else slice(0, 33)
    xt, gt, it, yt = load(f, "train", channels, args.trajectories)
    xv, gv, iv, yv = load(f, "test", channels, args.trajectories)
    yt, yv = yt[:, args.component], yv[:, args.component]
    c = xt.shape[1]
    if args.siamese:
        enc = torch.nn.Sequential(encoder(c, 256), torch.nn.LayerNorm(256))
        head = torch.nn.Sequential(torch.nn.Linear(4 * 256, 256), torch.nn.GELU(), torch.nn.Linear(256, 1))
        params = list(enc.parameters()) + list(head.parameters())

        def net(x, g):
            a, b = enc(x), enc(g)
            return head(torch.cat([a, b, a - b, a * b], 1)).squeeze(1)
    else:
        body = torch.nn.Sequential(encoder(2 * c, 256), torch.nn.GELU(), torch.nn.Linear(256, 1))
        params = list(body.parameters())

        def net(x, g):
            return body(torch.cat([x, g], 1)).squeeze(1)
    opt = torch.optim.AdamW(params, 1e-3, weight_decay=1e-4)
    median = yt.median()
    # The small-rotation column only for Δθ; for the other components it is the whole test split.
    small = yv.abs() < np.radians(20) / sigma[3] if args.component == 3 else torch.ones_like(yv, dtype=torch.bool)
    print(f"{len(yt)} training and {len(yv)} test frames; component {args.component}; channels {args.channels}; "
          f"{'siamese' if args.siamese else 'joint'} network", flush=True)
    subset = "MAE, |label| < 20°" if args.component == 3 else "MAE (all)"
    print(f"| epoch | test MAE | median error | {subset} | s |\n|---:|---:|---:|---:|---:|")
    print(f"| median predictor | {(yv - median).abs().mean():.3f} | {(yv - median).abs().median():.3f} | "
          f"{(yv - median)[small].abs().mean():.3f} | |")
    t0 = time.time()
    for epoch in range(args.epochs):
        perm = torch.randperm(len(yt))
        for k in range(0, len(yt), 64):
            b = perm[k:k + 64]
            loss = torch.nn.functional.smooth_l1_loss(net(xt[b].float(), gt[it[b]].float()), yt[b], beta=0.1)
            opt.zero_grad()
            loss.backward()
            opt.step()
        if epoch % 5 == 4 or epoch == args.epochs - 1:
            with torch.no_grad():
                p = torch.cat([net(xv[k:k + 256].float(), gv[iv[k:k + 256]].float()) for k in range(0, len(yv), 256)])
            d = (p - yv).abs()
            print(f"| {epoch + 1} | {d.mean():.3f} | {d.median():.3f} | {d[small].mean():.3f} | {time.time() - t0:.0f} |",
                  flush=True)


if __name__ == "__main__":
    main()
