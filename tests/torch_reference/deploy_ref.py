"""Reads an exported runtime model (wmvs export's model.wmvs) with PyTorch, loads it into the reference world
model and policy (shared/anchors/torch_wmvs.py) and runs one deployment step on inputs written by
tests/test_runtime_model.cpp, so the test can compare the C++ runtime against it.
usage: deploy_ref.py TORCH_WMVS.py MODEL.wmvs IN.safetensors OUT.safetensors
Inputs: "frames" (11 + 1, 33, 32, 32): the history's adapter inputs then the goal's; "q", "a_prev" (1, 11, 7),
"dt" (1, 11, 1). Outputs: "z", "z_g", "e", "action".
"""
import importlib.util
import json
import struct
import sys

import torch

import safetensors_io as st
from policy_ref import load_into, policy_torch_name
from world_model_ref import to_torch_name


def main():
    ref_path, model_path, src, dst = sys.argv[1:5]
    spec = importlib.util.spec_from_file_location("torch_wmvs", ref_path)
    ref = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ref)
    with open(model_path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        meta = json.loads(f.read(n)).get("__metadata__", {})
    if meta.get("format") != "wmvs-model" or meta.get("version") != "1":
        raise ValueError(f"{model_path}: not a version 1 WM-VS model file")
    t = {k: torch.from_numpy(v) for k, v in st.load(model_path).items()}
    wm = ref.WorldModel().eval()
    pi = ref.Policy().eval()
    load_into(wm, t, "world_model.", to_torch_name)
    load_into(pi, t, "policy.", policy_torch_name)

    x = {k: torch.from_numpy(v) for k, v in st.load(src).items()}
    T = x["q"].shape[1]
    with torch.no_grad():
        v_all = wm.adapter(x["frames"])
        z = wm.encoder(v_all[:T][None], x["q"], x["a_prev"], x["dt"])
        z_g = wm.encoder.encode_goal(v_all[T:])
        e = wm.err(z, z_g)
        action = pi(z, z_g, x["q"])
    st.save(dst, {k: v.numpy() for k, v in {"z": z, "z_g": z_g, "e": e, "action": action}.items()})


if __name__ == "__main__":
    main()
