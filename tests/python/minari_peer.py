"""Minari's side of the dataset tests: makes datasets with Minari's own DataCollector and reads
ours with minari.load_dataset.

JSON on stdin, {"root": MINARI_DATASETS_PATH, "op": ...}:
- "make": {"env": Gymnasium id, "dataset_id", "episodes", "seed"}: seeded random actions,
  episodes run to Gymnasium's time limit or 50 steps; writes the dataset (arrow storage).
- "compare": {"dataset_id", "demos": an .npz demo file, "low", "high": the action bounds}:
  reads the dataset with minari.load_dataset and gives the largest difference from the demo
  file (observations, next observations, actions in the environment's units, rewards), and
  what the dataset says of itself; "recover": false leaves the environment unmade.
"""

import json
import os
import sys
import warnings

warnings.filterwarnings("ignore")

import numpy as np


def make(req):
    import gymnasium as gym
    from minari import DataCollector

    env = DataCollector(gym.make(req["env"], max_episode_steps=50), data_format="arrow", record_infos=False)
    env.action_space.seed(req["seed"])
    for ep in range(req["episodes"]):
        env.reset(seed=req["seed"] + ep)
        while True:
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            if term or trunc:
                break
    ds = env.create_dataset(dataset_id=req["dataset_id"], algorithm_name="random")
    return {"episodes": ds.total_episodes, "steps": ds.total_steps}


def flat(obs):
    """Our observation from Minari's: FetchReach's Dict is observation, then desired_goal."""
    if isinstance(obs, dict):
        assert np.array_equal(obs["achieved_goal"], obs["observation"][:, :3]), "achieved_goal"
        return np.concatenate([obs["observation"], obs["desired_goal"]], axis=1)
    return obs


def compare(req):
    import minari

    d = minari.load_dataset(req["dataset_id"])
    demos = np.load(req["demos"])
    lengths = demos["episode_lengths"]
    low, high = np.array(req["low"]), np.array(req["high"])
    diffs = {"observations": 0.0, "next_observations": 0.0, "actions": 0.0, "rewards": 0.0}
    start = 0
    for ep, n in zip(d.iterate_episodes(), lengths):
        sl = slice(start, start + n)
        acts = low + (demos["actions"][sl] + 1.0) / 2.0 * (high - low)
        obs = flat(ep.observations)
        for k, ours, theirs in [
            ("observations", demos["observations"][sl], obs[:-1]),
            ("next_observations", demos["next_observations"][sl], obs[1:]),
            ("actions", acts, ep.actions),
            ("rewards", demos["rewards"][sl], ep.rewards),
        ]:
            diffs[k] = max(diffs[k], float(np.max(np.abs(np.asarray(ours, dtype=np.float64) - theirs))))
        start += n
    # FetchReach cannot be made in Python on MuJoCo 3.17 (gymnasium-robotics asserts on its
    # joints): "recover": false skips it.
    env = d.recover_environment() if req.get("recover", True) and "env_spec" in d.storage.metadata else None
    return {
        "diffs": diffs,
        "episodes": d.total_episodes,
        "steps": d.total_steps,
        "observation_space": str(d.observation_space),
        "action_space": str(d.action_space),
        "env": env.spec.id if env is not None else None,
        "truncated_last": bool(next(d.iterate_episodes()).truncations[-1]),
    }


req = json.load(sys.stdin)
os.environ["MINARI_DATASETS_PATH"] = req["root"]
print(json.dumps({"make": make, "compare": compare}[req["op"]](req)))
