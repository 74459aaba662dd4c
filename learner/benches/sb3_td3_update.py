"""Stable-Baselines3's TD3 update time, for comparison with `cargo bench --bench update`:
Reacher-sized spaces (10 observations, 2 actions in [-1, 1]) on a random stand-in env (only the
update is timed, so no simulator is needed), net_arch [400, 300] for actor and critics, batch
100, policy delay 2, PyTorch on the CPU with the thread count given (default 2). Prints one JSON
line: the median and least milliseconds per update over blocks of 20 updates, as our bench."""
import json
import sys
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import TD3

threads = int(sys.argv[1]) if len(sys.argv) > 1 else 2
updates = int(sys.argv[2]) if len(sys.argv) > 2 else 300
torch.set_num_threads(threads)
class ReacherSized(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (10,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), -float(np.abs(action).sum()), False, False, {}


env = gym.wrappers.TimeLimit(ReacherSized(), 50)
model = TD3("MlpPolicy", env, batch_size=100, learning_starts=0, policy_delay=2, device="cpu",
            policy_kwargs=dict(net_arch=[400, 300]), train_freq=(10_000, "step"), seed=0, verbose=0)
model.learn(total_timesteps=1000)  # fills the replay buffer; train_freq keeps it from updating
model.train(gradient_steps=20, batch_size=100)  # warm-up
BLOCK = 20
blocks = []
for _ in range(max(1, -(-updates // BLOCK))):
    start = time.perf_counter()
    model.train(gradient_steps=BLOCK, batch_size=100)
    blocks.append((time.perf_counter() - start) * 1e3 / BLOCK)
blocks.sort()
print(json.dumps({"variant": "sb3_td3", "threads": threads, "ms_per_update": round(blocks[len(blocks) // 2], 3),
                  "min_ms": round(blocks[0], 3), "torch": torch.__version__}))
