"""Stable-Baselines3's TD3 `learn()` on a Gymnasium environment, for `awet bench train`: the
networks, batch, learning rate, gamma, tau, policy delay, target smoothing and exploration noise
of our run's config (argv[1], JSON), one gradient step per environment step taken after each
episode as ours does (train_freq one episode, gradient_steps -1), PyTorch on the CPU with the
thread count given. Prints one JSON line: steps, updates and seconds of `learn()`."""
import json
import sys
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import TD3
from stable_baselines3.common.noise import NormalActionNoise

cfg = json.loads(sys.argv[1])
torch.set_num_threads(cfg["threads"])
env = gym.make(cfg["env"], max_episode_steps=cfg["episode_steps"])
act = env.action_space.shape[0]
# Our exploration noise is on the normalized [-1, 1] scale; SB3's on the env's own.
half_range = (env.action_space.high - env.action_space.low) / 2.0
noise = NormalActionNoise(mean=np.zeros(act), sigma=cfg["exploration_sigma"] * half_range)
model = TD3("MlpPolicy", env, learning_rate=cfg["lr"], buffer_size=cfg["buffer_size"], learning_starts=0,
            batch_size=cfg["batch_size"], tau=cfg["tau"], gamma=cfg["gamma"], train_freq=(1, "episode"),
            gradient_steps=-1, action_noise=noise, policy_delay=cfg["policy_delay"],
            target_policy_noise=cfg["target_noise"], target_noise_clip=cfg["target_noise_clip"],
            policy_kwargs=dict(net_arch=cfg["hidden"]), device="cpu", seed=cfg["seed"], verbose=0)
start = time.perf_counter()
model.learn(total_timesteps=cfg["steps"])
seconds = time.perf_counter() - start
print(json.dumps({"steps": model.num_timesteps, "updates": int(model._n_updates), "seconds": seconds,
                  "threads": cfg["threads"], "env": cfg["env"], "torch": torch.__version__}))
