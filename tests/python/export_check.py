"""Reads an exported policy the way a user elsewhere would, and compares its actions with ours.

JSON on stdin: {"onnx": path, "safetensors": path, "obs": path (.npy, [n, obs_dim]),
"actions": path (.npy, [n, act_dim], from `awet act`)}. The ONNX model is checked with
`onnx.checker` (full check, shape inference) and run with onnxruntime; the safetensors file is
read with safetensors + numpy and its SB3-named layers run as PyTorch's nn.Linear would
(x @ W.T + b). Prints JSON: the largest absolute difference of each against `awet act`, the
names and metadata read.
"""

import json
import sys

import numpy as np
import onnx
import onnxruntime as ort
from safetensors import safe_open


def onnx_actions(path, obs):
    model = onnx.load(path)
    onnx.checker.check_model(model, full_check=True)
    session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    inputs = [i.name for i in session.get_inputs()]
    outputs = [o.name for o in session.get_outputs()]
    (action,) = session.run(["action"], {"observation": obs.astype(np.float32)})
    meta = {p.key: p.value for p in model.metadata_props}
    return action, {"inputs": inputs, "outputs": outputs, "opset": model.opset_import[0].version, "metadata": meta}


def safetensors_actions(path, obs):
    with safe_open(path, framework="numpy") as f:
        meta = f.metadata()
        t = {k: f.get_tensor(k) for k in f.keys()}
    sac = meta["policy"] == "sac"
    hidden = sorted(
        {int(k.split(".")[2]) for k in t if k.startswith("actor.latent_pi." if sac else "actor.mu.")}
    )
    prefix = "actor.latent_pi." if sac else "actor.mu."
    x = obs.astype(np.float32)
    layers = [(t[f"{prefix}{i}.weight"], t[f"{prefix}{i}.bias"]) for i in hidden]
    if sac:
        layers.append((t["actor.mu.weight"], t["actor.mu.bias"]))
    for k, (w, b) in enumerate(layers):
        x = x @ w.T + b
        if k + 1 < len(layers):
            x = np.maximum(x, 0.0)
    low = np.array(json.loads(meta["action_low"]), dtype=np.float32)
    high = np.array(json.loads(meta["action_high"]), dtype=np.float32)
    action = low + (np.tanh(x) + 1.0) / 2.0 * (high - low)
    return action, {"names": sorted(t), "metadata": meta}


def main():
    req = json.load(sys.stdin)
    obs = np.load(req["obs"])
    ours = np.load(req["actions"])
    a_onnx, info_onnx = onnx_actions(req["onnx"], obs)
    a_st, info_st = safetensors_actions(req["safetensors"], obs)
    print(
        json.dumps(
            {
                "onnx_max_abs_diff": float(np.max(np.abs(a_onnx - ours))),
                "safetensors_max_abs_diff": float(np.max(np.abs(a_st - ours))),
                "actions_max_abs": float(np.max(np.abs(ours))),
                "actions_spread": float(np.max(ours) - np.min(ours)),
                "onnx": info_onnx,
                "safetensors": info_st,
            }
        )
    )


if __name__ == "__main__":
    main()
