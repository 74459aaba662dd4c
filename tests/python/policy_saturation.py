"""Is a trained deterministic policy pinned at its action bounds?

A TD3 actor ends in tanh. Once its pre-activations grow large, tanh's gradient vanishes, so
the critic can no longer move the actor, and the deterministic policy gives the same bound
actions whatever the state. This script runs each run directory's `policy.npz` (the exported
actor, input scaling folded in; see common/src/mlp.rs) on the observations of a demonstration
file, and prints per action dimension the share of states where |tanh| > 0.99, the mean and
std of the action, and how many hidden ReLU units are never active on those states.

Run: $(deploy/test-venv.sh) tests/python/policy_saturation.py demos/reacher.npz results/runs/HASH...
"""
import sys

import numpy as np


def actions(policy, obs):
    """The deterministic action tanh(z) and the per-layer activity of the hidden units."""
    layers = sorted({k.split("_")[0] for k in policy.files if k.startswith("layer")},
                    key=lambda name: int(name[len("layer"):]))
    h, dead = obs, []
    for i, name in enumerate(layers):
        h = h @ policy[f"{name}_weight"] + policy[f"{name}_bias"]
        if i + 1 < len(layers):
            h = np.maximum(h, 0.0)
            dead.append(int((h.max(axis=0) == 0.0).sum()))
    if "gaussian" in policy.files and bool(policy["gaussian"][0]):
        h = h[:, : h.shape[1] // 2]
    return np.tanh(h), dead


def main(argv):
    if len(argv) < 3:
        sys.exit(__doc__)
    demos = np.load(argv[1])
    obs = demos["observations"].reshape(-1, demos["observations"].shape[-1])
    print(f"{obs.shape[0]} states from {argv[1]}")
    for run in argv[2:]:
        try:
            policy = np.load(f"{run}/policy.npz")
        except OSError as e:
            print(f"{run}: {e}")
            continue
        a, dead = actions(policy, obs)
        pinned = " ".join(f"{v:.0%}" for v in (np.abs(a) > 0.99).mean(axis=0))
        mean = " ".join(f"{v:+.2f}" for v in a.mean(axis=0))
        std = " ".join(f"{v:.2f}" for v in a.std(axis=0))
        units = " ".join(str(d) for d in dead)
        print(f"{run}: |a| > 0.99: {pinned}; mean {mean}; std {std}; never-active units per hidden layer: {units}")


if __name__ == "__main__":
    main(sys.argv)
