"""Runs the PyTorch reference policy (shared/anchors/torch_wmvs.py) in float64 on weights and inputs written
by tests/test_stage2.cpp, and writes its outputs and gradients for comparison.

usage: policy_ref.py TORCH_WMVS.py policy IN.safetensors OUT.safetensors
       policy_ref.py TORCH_WMVS.py stage2 IN.safetensors OUT.safetensors

policy: "pparam.<our name>" for every policy parameter, "in.z", "in.z_g" (B,D), "in.q_hist" (B,11,7),
        "in.probe" (B,7). Writes "a" = pi(z, z_g, q_hist) and the gradients of sum(a·probe) under
        "grad.<our name>" and "grad_in.{z,z_g,q_hist}".
stage2: additionally "param.<our name>" for the world model (world_model_ref.py's mapping) and the
        reference's stage2_batch fields "in.frames" (B,11,C,S,S), "in.goal", "in.q", "in.a_prev", "in.dt"
        (B,11,·), "in.a_D" (B,7), "in.dt_t" (B,1), "in.e_t", "in.e_tp1" (B,4), σ = 1 (the labels are σ
        units). Writes "loss" = stage2_loss(wm, pi, b, σ) and its gradients under "grad.<our name>"; the
        world model's parameters must get none.
"""
import importlib.util
import re
import sys

import torch

import safetensors_io as st
from world_model_ref import _LAYER, is_identity_normalization, to_torch_name


def policy_torch_name(name):
    if name == "pos.weight":
        return "pos"
    m = re.match(r"layers\.(\d+)\.(.*)", name)
    if m:
        i, sub = m.groups()
        for ours, theirs in _LAYER.items():
            if sub.startswith(ours):
                return f"enc.layers.{i}.{theirs}{sub[len(ours):]}"
        raise KeyError(name)
    return name  # p_z, p_g, p_e, p_q, norm, head keep their names


def load_into(module, tensors, prefix, mapping):
    state = module.state_dict()
    ours = {}
    for name, value in tensors.items():
        if not name.startswith(prefix):
            continue
        our_name = name[len(prefix):]
        if is_identity_normalization(our_name, value):
            continue
        theirs = mapping(our_name)
        if theirs not in state:
            raise KeyError(f"{our_name} maps to {theirs}, which the reference does not have")
        if tuple(state[theirs].shape) != tuple(value.shape):
            raise ValueError(f"{our_name} {tuple(value.shape)} vs {theirs} {tuple(state[theirs].shape)}")
        ours[theirs] = our_name
        state[theirs] = value
    missing = sorted(set(state) - set(ours) - {"encoder.causal"})
    if missing:
        raise KeyError(f"reference tensors not provided: {missing}")
    module.load_state_dict(state, strict=True)
    return ours


def main():
    ref_path, mode, src, dst = sys.argv[1:5]
    spec = importlib.util.spec_from_file_location("torch_wmvs", ref_path)
    ref = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ref)
    t = {k: torch.from_numpy(v) for k, v in st.load(src).items()}
    x = {k[len("in."):]: v for k, v in t.items() if k.startswith("in.")}

    pi = ref.Policy().double().train()
    pol_names = load_into(pi, t, "pparam.", policy_torch_name)
    out = {}
    if mode == "policy":
        z, zg, qh = (x[k].clone().requires_grad_(True) for k in ("z", "z_g", "q_hist"))
        a = pi(z, zg, qh)
        (a * x["probe"]).sum().backward()
        out["a"] = a.detach().numpy()
        out["grad_in.z"], out["grad_in.z_g"], out["grad_in.q_hist"] = (v.grad.numpy() for v in (z, zg, qh))
    elif mode == "stage2":
        wm = ref.WorldModel().double().eval()
        load_into(wm, t, "param.", to_torch_name)
        wm.requires_grad_(False)
        loss = ref.stage2_loss(wm, pi, x, torch.ones(4, dtype=torch.float64))
        loss.backward()
        if any(p.grad is not None for p in wm.parameters()):
            raise RuntimeError("the reference world model received gradients")
        out["loss"] = loss.detach().reshape(1).numpy()
    else:
        raise ValueError(mode)
    params = dict(pi.named_parameters())
    for theirs, name in pol_names.items():
        out["grad." + name] = params[theirs].grad.numpy()
    st.save(dst, out)


if __name__ == "__main__":
    main()
