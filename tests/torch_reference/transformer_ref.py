"""Runs torch.nn.TransformerEncoder (pre-norm, GELU, no dropout) on weights and an input written by
tests/test_nn_torch.cpp, and writes the output and the gradients of sum(y * probe) for comparison.

usage: transformer_ref.py IN.safetensors OUT.safetensors LAYERS HEADS FF CAUSAL
"""
import sys

import torch

import safetensors_io as st


def main():
    src, dst, layers, heads, ff, causal = sys.argv[1], sys.argv[2], *map(int, sys.argv[3:7])
    t = {k: torch.from_numpy(v) for k, v in st.load(src).items()}
    x, probe = t["input"].clone().requires_grad_(True), t["probe"]
    d = x.shape[-1]
    layer = torch.nn.TransformerEncoderLayer(d, heads, ff, dropout=0.0, activation="gelu", batch_first=True,
                                             norm_first=True)
    enc = torch.nn.TransformerEncoder(layer, layers, enable_nested_tensor=False).double()
    ours_to_torch = {"norm1": "norm1", "norm2": "norm2", "attn.qkv.weight": "self_attn.in_proj_weight",
                     "attn.qkv.bias": "self_attn.in_proj_bias", "attn.out": "self_attn.out_proj",
                     "ff1": "linear1", "ff2": "linear2"}
    with torch.no_grad():
        state = {}
        for name, value in t.items():
            if name in ("input", "probe"):
                continue
            i, rest = name.split(".", 1)
            for ours, theirs in ours_to_torch.items():
                if rest.startswith(ours):
                    rest = theirs + rest[len(ours):]
                    break
            state[f"layers.{i}.{rest}"] = value
        enc.load_state_dict(state, strict=True)
    T = x.shape[1]
    mask = torch.triu(torch.full((T, T), float("-inf"), dtype=torch.float64), 1) if causal else None
    y = enc(x, mask=mask)
    (y * probe).sum().backward()
    out = {"output": y.detach().numpy(), "grad_input": x.grad.numpy()}
    for name, p in enc.named_parameters():
        out["grad." + name] = p.grad.numpy()
    st.save(dst, out)


if __name__ == "__main__":
    main()
