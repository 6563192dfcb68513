"""Plain PyTorch DINOv2 ViT-S/14 on a 448x448 image, written from the architecture description (not from the
C++ code), as the reference for tests/test_dinov2.cpp.

  dinov2_ref.py WEIGHTS IMAGE OUT
      WEIGHTS: safetensors in Hugging Face `facebook/dinov2-small` layout; IMAGE: safetensors holding
      "image" (448, 448, 3), values 0..255. Writes OUT with, for mode in {original, hf}:
        pos_<mode>  (1025, 384) the resampled position table (fp32, as the models compute it)
        pos64_<mode> the same resampled in float64 (for the original mode torch then also forms the scale
                    1/scale_factor in double, while fp32 rounds it to float)
        grid_<mode> (32, 32, 384) the L2-normalized final-LayerNorm patch tokens, forward in fp32 as the
                    models run (this torch build takes ~5 s per fp32 forward on 2 cores, ~10 s in fp64)
  dinov2_ref.py bench [ITERS]
      Times the same forward in fp32 under no_grad with 2 threads on random weights; prints the median ms.
"""
import math
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from safetensors_io import load, save

DIM, DEPTH, HEADS, MLP, PATCH, GRID = 384, 12, 6, 1536, 14, 32
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


def interpolate_pos(pos, mode, dtype=torch.float32):
    """pos (1, 1 + M*M, D) -> (1, 1 + 32*32, D), resampled in `dtype` (the models use fp32); the CLS position
    is kept."""
    pos = pos.to(dtype)
    cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
    m = int(math.sqrt(patch_pos.shape[1]))
    patch_pos = patch_pos.reshape(1, m, m, DIM).permute(0, 3, 1, 2)
    if mode == "original":
        # facebookresearch/dinov2 adds interpolate_offset 0.1 and passes a scale factor.
        s = float(GRID + 0.1) / m
        kw = dict(scale_factor=(s, s))
    else:
        # Hugging Face transformers passes the target size.
        kw = dict(size=(GRID, GRID))
    patch_pos = F.interpolate(patch_pos, mode="bicubic", align_corners=False, antialias=False, **kw)
    assert patch_pos.shape[-2:] == (GRID, GRID), patch_pos.shape
    patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, GRID * GRID, DIM)
    return torch.cat([cls_pos, patch_pos], dim=1)


def forward(w, image, pos, dtype):
    """image (448, 448, 3) float 0..255 -> (32, 32, 384)."""
    x = image.float() / 255.0
    x = (x - torch.tensor(MEAN)) / torch.tensor(STD)
    x = x.permute(2, 0, 1).unsqueeze(0).to(dtype)
    g = lambda k: w[k].to(dtype)
    x = F.conv2d(x, g("embeddings.patch_embeddings.projection.weight"),
                 g("embeddings.patch_embeddings.projection.bias"), stride=PATCH)
    x = x.flatten(2).transpose(1, 2)  # (1, 1024, D)
    x = torch.cat([g("embeddings.cls_token").expand(1, -1, -1), x], dim=1) + pos.to(dtype)
    t = x.shape[1]
    for i in range(DEPTH):
        p = f"encoder.layer.{i}."
        h = F.layer_norm(x, (DIM,), g(p + "norm1.weight"), g(p + "norm1.bias"), eps=1e-6)
        heads = []
        for n in ("query", "key", "value"):
            y = F.linear(h, g(p + f"attention.attention.{n}.weight"), g(p + f"attention.attention.{n}.bias"))
            heads.append(y.view(1, t, HEADS, DIM // HEADS).transpose(1, 2))
        q, k, v = heads
        # Scaling q rather than the (6, T, T) scores, as the original Attention does (and much cheaper).
        a = torch.softmax((q * (DIM // HEADS) ** -0.5) @ k.transpose(-2, -1), dim=-1) @ v
        a = a.transpose(1, 2).reshape(1, t, DIM)
        a = F.linear(a, g(p + "attention.output.dense.weight"), g(p + "attention.output.dense.bias"))
        x = x + g(p + "layer_scale1.lambda1") * a
        h = F.layer_norm(x, (DIM,), g(p + "norm2.weight"), g(p + "norm2.bias"), eps=1e-6)
        h = F.gelu(F.linear(h, g(p + "mlp.fc1.weight"), g(p + "mlp.fc1.bias")))
        h = F.linear(h, g(p + "mlp.fc2.weight"), g(p + "mlp.fc2.bias"))
        x = x + g(p + "layer_scale2.lambda1") * h
    x = F.layer_norm(x, (DIM,), g("layernorm.weight"), g("layernorm.bias"), eps=1e-6)
    return F.normalize(x[0, 1:], dim=-1).reshape(GRID, GRID, DIM)


def random_weights():
    r = lambda *s: torch.randn(*s) * 0.02
    w = {"embeddings.cls_token": torch.randn(1, 1, DIM),
         "embeddings.position_embeddings": torch.randn(1, 1370, DIM) * 0.5,
         "embeddings.patch_embeddings.projection.weight": r(DIM, 3, PATCH, PATCH),
         "embeddings.patch_embeddings.projection.bias": r(DIM),
         "layernorm.weight": torch.ones(DIM), "layernorm.bias": torch.zeros(DIM)}
    for i in range(DEPTH):
        p = f"encoder.layer.{i}."
        for n in ("norm1", "norm2"):
            w[p + n + ".weight"], w[p + n + ".bias"] = torch.ones(DIM), torch.zeros(DIM)
        for n in ("query", "key", "value"):
            w[p + f"attention.attention.{n}.weight"], w[p + f"attention.attention.{n}.bias"] = r(DIM, DIM), r(DIM)
        w[p + "attention.output.dense.weight"], w[p + "attention.output.dense.bias"] = r(DIM, DIM), r(DIM)
        w[p + "layer_scale1.lambda1"] = w[p + "layer_scale2.lambda1"] = torch.full((DIM,), 0.5)
        w[p + "mlp.fc1.weight"], w[p + "mlp.fc1.bias"] = r(MLP, DIM), r(MLP)
        w[p + "mlp.fc2.weight"], w[p + "mlp.fc2.bias"] = r(DIM, MLP), r(DIM)
    return w


def bench(iters):
    torch.set_num_threads(2)
    w = random_weights()
    image = torch.randint(0, 256, (448, 448, 3)).float()
    with torch.no_grad():
        pos = interpolate_pos(w["embeddings.position_embeddings"], "original")  # once, as at load
        for _ in range(2):
            forward(w, image, pos, torch.float32)
        ts = []
        for _ in range(iters):
            t0 = time.perf_counter()
            forward(w, image, pos, torch.float32)
            ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    print(f"torch {torch.__version__} fp32 no_grad threads=2: median {ts[len(ts) // 2]:.1f} ms "
          f"(min {ts[0]:.1f}, max {ts[-1]:.1f}, {iters} iters)")


def main():
    if sys.argv[1] == "bench":
        bench(int(sys.argv[2]) if len(sys.argv) > 2 else 10)
        return
    wpath, ipath, opath = sys.argv[1:4]
    torch.set_num_threads(2)
    w = {k: torch.from_numpy(v) for k, v in load(wpath).items()}
    image = torch.from_numpy(load(ipath)["image"])
    out = {}
    with torch.no_grad():
        for mode in ("original", "hf"):
            pos = interpolate_pos(w["embeddings.position_embeddings"], mode)
            out["pos_" + mode] = pos[0].numpy().astype(np.float32)
            pos64 = interpolate_pos(w["embeddings.position_embeddings"], mode, torch.float64)
            out["pos64_" + mode] = pos64[0].numpy().astype(np.float32)
            out["grid_" + mode] = forward(w, image, pos, torch.float32).numpy()
    save(opath, out)


if __name__ == "__main__":
    main()
