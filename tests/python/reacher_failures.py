"""Where do a Reacher policy's failed test episodes fail?

Runs each run directory's `policy.npz` (deterministic, §7: 100-step episodes, success when the
mean fingertip–target distance over the last 10 steps is at most 0.02 m) in Gymnasium's own
`Reacher-v5` on episodes seeded 10 000, 10 001, …, and prints for the failed ones: the mean
distance over their last 10 steps and over steps 41–50 (the end of a 50-step training episode),
how many were already within 0.02 m over steps 41–50 (they drift off after training's horizon),
the closest they came and when, and the joints' speed at the end (near 0: the arm came to rest
short of the target).

Run: $(deploy/test-venv.sh) tests/python/reacher_failures.py EPISODES RUN_DIR...
"""
import sys

import gymnasium as gym
import numpy as np

from policy_saturation import actions

SUCCESS = 0.02


def episode(env, policy, seed):
    """Distances to the target after each of 100 steps, and |joint velocity| at the end."""
    obs, _ = env.reset(seed=seed)
    dist = []
    for _ in range(100):
        act, _ = actions(policy, obs[None, :])
        obs, *_ = env.step(act[0])
        dist.append(np.linalg.norm(obs[8:10]))
    return np.array(dist), np.abs(obs[6:8]).sum()


def main(argv):
    if len(argv) < 3:
        sys.exit(__doc__)
    n = int(argv[1])
    env = gym.make("Reacher-v5")
    for run in argv[2:]:
        policy = np.load(f"{run}/policy.npz")
        rows = []
        for k in range(n):
            d, speed = episode(env, policy, 10_000 + k)
            rows.append((d[-10:].mean(), d[40:50].mean(), d.min(), d.argmin() + 1, speed))
        rows = np.array(rows)
        failed = rows[rows[:, 0] > SUCCESS]
        print(f"{run}: success {100 * (1 - len(failed) / n):.1f}% of {n}")
        if len(failed) == 0:
            continue
        print(f"  {len(failed)} failed: mean distance over the last 10 steps {failed[:, 0].mean():.4f} m, "
              f"over steps 41-50 {failed[:, 1].mean():.4f} m; within {SUCCESS} m over steps 41-50: "
              f"{int((failed[:, 1] <= SUCCESS).sum())}; closest {failed[:, 2].mean():.4f} m "
              f"(mean step {failed[:, 3].mean():.0f}); at rest at the end (|joint velocity| < 0.01): "
              f"{int((failed[:, 4] < 0.01).sum())}")


if __name__ == "__main__":
    main(sys.argv)
