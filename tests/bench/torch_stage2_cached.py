#!/usr/bin/python3
"""The PyTorch reference's Stage 2 step on latents computed beforehand: the like-for-like counterpart of
`bench_stage2 --cached-latents` (wmvs trains Stage 2 on cached latents, the reference recomputes them).

The model, batch and loss are ../shared/anchors/torch_wmvs.py's (imported, not copied), except that z_t and
z_g come from one no-grad pass before timing instead of inside every step; everything after them (K = 3
imagined steps of policy -> dynamics -> error head, the losses, backward, AdamW) is the anchor's
stage2_loss body. Runs in the anchor's environment (OpenBLAS-OpenMP, AVX-512, jemalloc), as
run_torch_anchor.sh sets it.

usage: tests/bench/torch_stage2_cached.py [--anchors ../shared/anchors] [--batches 16 64] [--iters 10]
"""
import argparse
import json
import os
import sys

ENV = {"LD_LIBRARY_PATH": "/usr/lib/x86_64-linux-gnu/openblas-openmp", "OPENBLAS_CORETYPE": "SkylakeX",
       "ATEN_CPU_CAPABILITY": "avx512", "LD_PRELOAD": "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2",
       "MALLOC_CONF": "dirty_decay_ms:-1,muzzy_decay_ms:-1"}


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--anchors", default=os.path.join(here, "..", "..", "..", "shared", "anchors"))
    ap.add_argument("--batches", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if any(os.environ.get(k) != v for k, v in ENV.items()):
        os.execve(sys.executable, [sys.executable] + sys.argv, {**os.environ, **ENV})
    sys.path.insert(0, os.path.abspath(args.anchors))
    import torch
    import torch.nn.functional as F
    import torch_wmvs as A

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    wm, pi = A.WorldModel(0.0), A.Policy(0.0)
    sigma = torch.tensor([0.05, 0.05, 0.02, 0.1])
    wm.eval()
    wm.requires_grad_(False)
    pi.train()
    opt = torch.optim.AdamW(pi.parameters(), lr=3e-4, weight_decay=0.01)
    res = {}
    for B in args.batches:
        b = A.stage2_batch(B, g)
        with torch.no_grad():  # once, as the latent cache does
            v_all = wm.adapter(torch.cat([b["frames"].reshape(B * A.T, A.C_IN, A.HW, A.HW), b["goal"]], dim=0))
            z_t = wm.encoder(v_all[: B * A.T].view(B, A.T, A.D), b["q"], b["a_prev"], b["dt"])
            z_g = wm.encoder.encode_goal(v_all[B * A.T:])

        def loss_on_latents(K=A.K_IMAG):  # torch_wmvs.stage2_loss after its no-grad block
            dt = b["dt_t"]
            d_t = A.servo_dist(b["e_t"], sigma)
            z, q_hist, q_k = z_t, b["q"], b["q"][:, -1]
            hinge, pen = [], []
            a0 = e_hat_next = None
            for k in range(1, K + 1):
                a = pi(z, z_g, q_hist)
                z = wm.dyn(z, q_k, a * dt, dt)
                q_k = q_k + a * dt
                q_hist = torch.cat([q_hist[:, 1:], q_k[:, None]], dim=1)
                e_hat = wm.err(z, z_g)
                if k == 1:
                    a0, e_hat_next = a, e_hat
                hinge.append(F.relu(A.servo_dist(e_hat, sigma) - (0.9 ** k * d_t + 0.02)))
                pen.append((a ** 2).mean(dim=-1))
            l_bc = F.smooth_l1_loss(a0, b["a_D"])
            l_err = F.smooth_l1_loss(e_hat_next / sigma, b["e_tp1"] / sigma)
            w_near = torch.exp(-d_t / 0.1)
            l_contract = torch.stack(hinge).mean() + 0.05 * (torch.stack(pen) * w_near).mean()
            return l_bc + l_err + l_contract

        def step():
            opt.zero_grad(set_to_none=True)
            loss_on_latents().backward()
            opt.step()

        med, lo, hi = A.bench(step, args.warmup, args.iters)
        res[f"stage2_cached_step_ms_b{B}"] = round(med, 2)
        print(f"stage2 on cached latents B={B:3d}: median {med:9.2f} ms  (min {lo:.2f}, max {hi:.2f})", flush=True)
    assert all(p.grad is None for p in wm.parameters()), "world model must stay frozen"
    print(json.dumps({**res, "torch": torch.__version__, "threads": args.threads}))


if __name__ == "__main__":
    main()
