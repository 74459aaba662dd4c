"""Pendulum near the top, read from a learner checkpoint (issue 30, docs/experiments.md,
"Pendulum's hold offset").

    $(deploy/test-venv.sh) tests/python/pendulum_hold.py RUN/checkpoints/checkpoint-000250.safetensors ...

For each checkpoint (a raw-input Pendulum run: `network.obs_norm = "none"`), prints:

- the policy at rest near the top: its torque at θ = 0, its slope dτ/dθ there (gravity alone is
  held only by a slope under −5 N·m/rad: θ̈ = 15 sin θ + 3 τ), and the rest points θ* where
  15 sin θ* + 3 μ(θ*, 0) = 0;
- the 100-step closed loop from 200 random resets (spec §6's reset, §7's horizon): the final |θ|;
- the critics against the true value: min(Q1, Q2) beside a Monte-Carlo Q^π (the action given,
  then the policy, 300 steps, γ = 0.98) on the last 2 000 states of D_A, near the top
  (|θ| < 0.2) and away from it;
- the per-sample gradient of each term of eq. 14 with respect to the policy's action: behaviour
  cloning (2 C_l (μ − a) on B_E), the critic's term on B_E (−(1 − C_l) s ∂Q/∂a) and on B_A
  (−s ∂Q/∂a), with the run's C_l and s = 1, or 1 / mean |Q| with `awet.q_norm = "mean_abs"`
  (the mean over D_A's last 2 000 and D_E, at their own actions), read from the checkpoint.
"""
import json
import struct
import sys
import tomllib

import numpy as np

G_OVER_INERTIA, TORQUE_GAIN, DT, GAMMA = 15.0, 3.0, 0.05, 0.98


def load(path):
    """The checkpoint's tensors (float64) and its run's config."""
    with open(path, "rb") as f:
        data = f.read()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8:8 + n])
    config = tomllib.loads(json.loads(header["__metadata__"]["state"])["config"])
    out = {}
    for k, v in header.items():
        dtype = {"F32": np.float32, "F64": np.float64}.get(v.get("dtype")) if k != "__metadata__" else None
        if dtype is None:
            continue
        s, e = v["data_offsets"]
        out[k] = np.frombuffer(data[8 + n + s:8 + n + e], dtype=dtype).reshape(v["shape"]).astype(np.float64)
    return out, config


def mlp(t, prefix, x, out_tanh):
    layers = 0
    while f"{prefix}/{layers}/weight" in t:
        layers += 1
    for k in range(layers):
        x = x @ t[f"{prefix}/{k}/weight"] + t[f"{prefix}/{k}/bias"]
        if k < layers - 1:
            x = np.maximum(x, 0.0)
    return np.tanh(x) if out_tanh else x


def obs(th, w):
    return np.stack([np.cos(th), np.sin(th), w], -1)


def torque(t, th, w):
    """The policy's torque in N·m (its normalized action × 2)."""
    return 2.0 * mlp(t, "actor", obs(th, w), True)[..., 0]


def q_min(t, o, a_norm):
    x = np.concatenate([o, a_norm[:, None]], 1)
    return np.minimum(mlp(t, "critic1", x, False)[:, 0], mlp(t, "critic2", x, False)[:, 0])


def step(th, w, u):
    w = np.clip(w + (G_OVER_INERTIA * np.sin(th) + TORQUE_GAIN * u) * DT, -8.0, 8.0)
    return th + w * DT, w


def wrap(th):
    return (th + np.pi) % (2 * np.pi) - np.pi


def mc_q(t, th, w, first_torque, steps=300):
    ret, disc, u = np.zeros_like(th), 1.0, first_torque
    for k in range(steps):
        if k > 0:
            u = np.clip(torque(t, th, w), -2.0, 2.0)
        ret += disc * -(wrap(th) ** 2 + 0.1 * w ** 2 + 0.001 * u ** 2)
        disc *= GAMMA
        th, w = step(th, w, u)
    return ret


def dq_da(t, o, a, eps=1e-3):
    return (q_min(t, o, np.clip(a + eps, -1, 1)) - q_min(t, o, np.clip(a - eps, -1, 1))) / (2 * eps)


def report(path):
    t, config = load(path)
    c_l = config["awet"]["c_l"]
    mean_abs = config["awet"].get("q_norm", "none") == "mean_abs"
    print(f"== {path}")
    ths = np.linspace(-0.3, 0.3, 601)
    u = torque(t, ths, np.zeros_like(ths))
    acc = G_OVER_INERTIA * np.sin(ths) + TORQUE_GAIN * u
    rest = ths[:-1][np.sign(acc[:-1]) != np.sign(acc[1:])]
    zero = np.zeros(1)
    slope = (torque(t, zero + 0.01, zero) - torque(t, zero - 0.01, zero))[0] / 0.02
    print(f"  policy at rest: τ(0) = {torque(t, zero, zero)[0]:+.3f} N·m, dτ/dθ(0) = {slope:+.2f} N·m/rad, "
          f"rest points θ* = {np.round(rest, 3).tolist()}")
    rng = np.random.default_rng(0)
    th, w = rng.uniform(-np.pi, np.pi, 200), rng.uniform(-1, 1, 200)
    for _ in range(100):
        th, w = step(th, w, np.clip(torque(t, th, w), -2, 2))
    print(f"  closed loop, 100 steps from 200 resets: final |θ| median {np.median(np.abs(wrap(th))):.4f}, "
          f"mean {np.mean(np.abs(wrap(th))):.4f}, within 0.15: {np.mean(np.abs(wrap(th)) < 0.15):.2f}")
    has_d_a = "d_a/obs" in t and len(t["d_a/obs"]) > 0
    if has_d_a:
        o, a = t["d_a/obs"][-2000:], t["d_a/act"][-2000:, 0]
        th_a = np.arctan2(o[:, 1], o[:, 0])
        true = mc_q(t, th_a, o[:, 2].copy(), 2.0 * a)
        err = q_min(t, o, a) - true
        near = np.abs(th_a) < 0.2
        print(f"  critics − Monte-Carlo Q^π on D_A's last 2000: near the top (n = {near.sum()}) {err[near].mean():+.2f} ± {err[near].std():.2f}"
              f" (true Q there {true[near].min():.2f} to {true[near].max():.2f}); away {err[~near].mean():+.2f} ± {err[~near].std():.2f}")
        mu_a = mlp(t, "actor", o, True)[:, 0]
        g_qa = np.abs(dq_da(t, o, mu_a))
        q_abs = [np.abs(q_min(t, o, a))]
    if "d_e/obs" in t:
        oe, ae = t["d_e/obs"], t["d_e/act"][:, 0]
        th_e = np.arctan2(oe[:, 1], oe[:, 0])
        mu_e = mlp(t, "actor", oe, True)[:, 0]
        g_bc = np.abs(2 * c_l * (mu_e - ae))
        g_qe = np.abs((1 - c_l) * dq_da(t, oe, mu_e))
        scale = 1.0
        if mean_abs:
            scale = 1.0 / np.concatenate((q_abs if has_d_a else []) + [np.abs(q_min(t, oe, ae))]).mean()
            g_qe *= scale
            if has_d_a:
                g_qa *= scale
        near_e = np.abs(th_e) < 0.2
        line = (f"  |∂L/∂a| per sample (C_l = {c_l}, s = {scale:.4f}), median near the top (all): BC {np.median(g_bc[near_e]):.4f} ({np.median(g_bc):.4f}), "
                f"critic on B_E {np.median(g_qe[near_e]):.3f} ({np.median(g_qe):.3f})")
        if has_d_a:
            line += f", critic on B_A {np.median(g_qa[near]):.3f} ({np.median(g_qa):.3f})"
        print(line)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    for p in sys.argv[1:]:
        report(p)
