"""Runs the PyTorch reference world model (shared/anchors/torch_wmvs.py) in float64 on weights and inputs
written by tests/test_world_model.cpp, and writes its outputs and the gradients of
sum(z·probe_z) + sum(z_g·probe_g) + sum(e·probe_e) + sum(e_next·probe_n) for comparison.

usage: world_model_ref.py TORCH_WMVS.py IN.safetensors OUT.safetensors

Input tensors: "param.<our name>" for every parameter and buffer of the C++ WorldModel, and "in.<name>"
for the inputs (frames (B·T + B, C, S, S): B·T history frames then B goal frames; q, a_prev, dt (B,T,*);
q_t, dq_dt (B,7), dt_t (B,1); probe_*). Gradients come back under "grad.<our name>".
"""
import importlib.util
import re
import sys

import torch

import safetensors_io as st

# Our adapter stages are named dw1, pw1, gn1, ...; the reference keeps them in one nn.Sequential with a GELU
# after every GroupNorm and Flatten before the last Linear.
_ADAPTER = {"dw1": "res.0", "pw1": "res.1", "gn1": "res.2", "dw2": "res.4", "pw2": "res.5", "gn2": "res.6",
            "dw3": "res.8", "pw3": "res.9", "gn3": "res.10", "proj": "res.13"}
_LAYER = {"norm1": "norm1", "norm2": "norm2", "attn.qkv.weight": "self_attn.in_proj_weight",
          "attn.qkv.bias": "self_attn.in_proj_bias", "attn.out": "self_attn.out_proj", "ff1": "linear1",
          "ff2": "linear2"}


def to_torch_name(name):
    top, rest = name.split(".", 1)
    if top == "adapter":
        if "." not in rest:  # the anchor_proj buffer
            return name
        head, tail = rest.split(".", 1)
        return f"adapter.{_ADAPTER.get(head, head)}.{tail}"
    if top == "encoder":
        if rest == "pos.weight":
            return "encoder.pos"
        m = re.match(r"layers\.(\d+)\.(.*)", rest)
        if m:
            i, sub = m.groups()
            for ours, theirs in _LAYER.items():
                if sub.startswith(ours):
                    return f"encoder.enc.layers.{i}.{theirs}{sub[len(ours):]}"
            raise KeyError(name)
        return name
    if top in ("dyn", "err"):
        m = re.match(r"mlp\.(\d+)\.(.*)", rest)
        return f"{top}.mlp.{2 * int(m.group(1))}.{m.group(2)}"  # Sequential(Linear, GELU, Linear, GELU, Linear)
    raise KeyError(name)


def is_identity_normalization(name, value):
    """Our ProprioNorm buffers, which the reference does not have: accepted only at their identity values."""
    if ".proprio." not in name and not name.startswith("proprio."):
        return False
    neutral = 0.0 if name.endswith("_mean") else 1.0
    if not torch.all(value == neutral):
        raise ValueError(f"{name} is not the identity; the reference has no input normalization")
    return True


def main():
    ref_path, src, dst = sys.argv[1:4]
    spec = importlib.util.spec_from_file_location("torch_wmvs", ref_path)
    ref = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ref)

    t = {k: torch.from_numpy(v) for k, v in st.load(src).items()}
    wm = ref.WorldModel().double().eval()
    state = wm.state_dict()
    ours = {}
    for name, value in t.items():
        if name.startswith("param."):
            our_name = name[len("param."):]
            if is_identity_normalization(our_name, value):
                continue
            theirs = to_torch_name(our_name)
            if theirs not in state:
                raise KeyError(f"{our_name} maps to {theirs}, which the reference does not have")
            if tuple(state[theirs].shape) != tuple(value.shape):
                raise ValueError(f"{our_name} {tuple(value.shape)} vs {theirs} {tuple(state[theirs].shape)}")
            ours[theirs] = our_name
            state[theirs] = value
    # The causal mask is the only reference tensor we do not carry (we build it inside attention).
    missing = sorted(set(state) - set(ours) - {"encoder.causal"})
    if missing:
        raise KeyError(f"reference tensors not provided: {missing}")
    wm.load_state_dict(state, strict=True)

    x = {k[len("in."):]: v for k, v in t.items() if k.startswith("in.")}
    B, T = x["q"].shape[:2]
    D = wm.adapter.norm.weight.shape[0]
    v_all = wm.adapter(x["frames"])
    v, v_g = v_all[: B * T].view(B, T, D), v_all[B * T:]
    z = wm.encoder(v, x["q"], x["a_prev"], x["dt"])
    z_g = wm.encoder.encode_goal(v_g)
    z_next = wm.dyn(z, x["q_t"], x["dq_dt"], x["dt_t"])
    e = wm.err(z, z_g)
    e_next = wm.err(z_next, z_g)
    loss = ((z * x["probe_z"]).sum() + (z_g * x["probe_g"]).sum() + (e * x["probe_e"]).sum() +
            (e_next * x["probe_n"]).sum())
    loss.backward()

    out = {"v_all": v_all, "z": z, "z_g": z_g, "z_next": z_next, "e": e, "e_next": e_next}
    out = {k: val.detach().numpy() for k, val in out.items()}
    params = dict(wm.named_parameters())
    for theirs, name in ours.items():
        if theirs in params:
            out["grad." + name] = params[theirs].grad.numpy()
    st.save(dst, out)


if __name__ == "__main__":
    main()
