"""A reference AWAC to compare ours against, on our demonstrations and our evaluation protocol.

The algorithm and defaults are those of CORL's offline-to-online AWAC (`algorithms/finetune/awac.py`,
Nair et al. 2020), written here in PyTorch for Gymnasium's `Reacher-v5`:

- actor: an MLP (3 x 256, ReLU) giving a Gaussian's mean, with a state-independent log sigma
  (a parameter, clamped to [-20, 2]); the likelihood is that Gaussian's on the stored action
  (no tanh); exploration samples it, clipped to the action bounds; evaluation takes the mean;
- twin critics (3 x 256), targets by Polyak averaging, the target action sampled from the actor;
- actor loss: -mean(w * log pi(a|s)), w = min(exp((Q(s, a) - Q(s, a~pi)) / lambda), 100), with Q the
  min of the twin critics;
- Adam, lr 3e-4, batch 256, one update per environment step, one buffer holding the
  demonstrations and the agent's transitions, states normalized by the demonstrations' mean and std;
- lambda 0.1, the value of every one of CORL's published fine-tuning configs
  (`configs/finetune/awac/*`: the AWAC paper's door, hammer, pen, relocate and antmaze; its
  dataclass default is 1).

What is the task's and not CORL's: gamma (0.98, spec 5), the reward (ours: -|fingertip - target|
after the step, not Gymnasium's with its control cost), 50-step training episodes whose time limit
bootstraps (done = 0), and the evaluation of spec 7 (100 deterministic test episodes of 100 steps,
success when the mean distance over the last 10 steps is <= 0.02). CORL's 10^6 offline updates do
not fit this machine; `--offline-steps` defaults to rlkit's 25 000.

`--policy tanh_gaussian` swaps the actor for ours (SAC's tanh-squashed Gaussian with a
state-dependent log sigma, the likelihood through atanh of the action clamped to 1 - 1e-6): the one
switch that isolates our actor's likelihood form.

Writes OUT/eval.jsonl (one line per evaluation) and OUT/report.json; prints one line per evaluation.
Run with the benchmarks' venv (PyTorch, Gymnasium, MuJoCo), from the repository root:

    "$(bash deploy/bench-venv.sh)" deploy/reference/awac.py --out results/reference/awac-corl-reacher-1000/seed0 --seed 0
"""
import argparse
import json
import math
import os
import time

import gymnasium as gym
import numpy as np
import torch
from torch import nn

SUCCESS_DISTANCE = 0.02
SUCCESS_WINDOW = 10


def mlp(inp, hidden, out):
    layers, last = [], inp
    for h in hidden:
        layers += [nn.Linear(last, h), nn.ReLU()]
        last = h
    layers.append(nn.Linear(last, out))
    return nn.Sequential(*layers)


class GaussianActor(nn.Module):
    """CORL's: mean from the MLP, log sigma a free vector."""

    def __init__(self, obs, act, hidden):
        super().__init__()
        self.net = mlp(obs, hidden, act)
        self.log_std = nn.Parameter(torch.zeros(act))

    def dist(self, s):
        return torch.distributions.Normal(self.net(s), self.log_std.clamp(-20.0, 2.0).exp())

    def log_prob(self, s, a):
        return self.dist(s).log_prob(a).sum(-1, keepdim=True)

    def sample(self, s):
        return self.dist(s).sample().clamp(-1.0, 1.0)

    def mean(self, s):
        return self.net(s).clamp(-1.0, 1.0)


class TanhGaussianActor(nn.Module):
    """Ours: tanh(m + sigma eps), [m, log sigma] from the MLP."""

    def __init__(self, obs, act, hidden):
        super().__init__()
        self.act = act
        self.net = mlp(obs, hidden, 2 * act)

    def _heads(self, s):
        h = self.net(s)
        return h[:, : self.act], h[:, self.act :].clamp(-20.0, 2.0)

    def log_prob(self, s, a):
        m, log_std = self._heads(s)
        a = a.clamp(-1.0 + 1e-6, 1.0 - 1e-6)
        u = torch.atanh(a)
        eps = (u - m) / log_std.exp()
        gauss = -0.5 * eps.square() - log_std - 0.5 * math.log(2 * math.pi)
        return (gauss - torch.log(1.0 - a.square() + 1e-6)).sum(-1, keepdim=True)

    def sample(self, s):
        m, log_std = self._heads(s)
        return torch.tanh(m + log_std.exp() * torch.randn_like(m))

    def mean(self, s):
        return torch.tanh(self._heads(s)[0])


class Buffer:
    def __init__(self, obs, act, capacity):
        self.s = np.zeros((capacity, obs), np.float32)
        self.a = np.zeros((capacity, act), np.float32)
        self.r = np.zeros((capacity, 1), np.float32)
        self.s2 = np.zeros((capacity, obs), np.float32)
        self.d = np.zeros((capacity, 1), np.float32)
        self.n, self.capacity = 0, capacity

    def add(self, s, a, r, s2, d):
        i = self.n % self.capacity
        self.s[i], self.a[i], self.r[i], self.s2[i], self.d[i] = s, a, r, s2, d
        self.n += 1

    def sample(self, rng, batch):
        idx = rng.integers(0, min(self.n, self.capacity), size=batch)
        return [torch.from_numpy(x[idx]) for x in (self.s, self.a, self.r, self.s2, self.d)]


def distance(obs):
    """Reacher-v5's last two observation entries are fingertip - target in the plane."""
    return float(np.linalg.norm(obs[8:10]))


def evaluate(actor, norm, episodes, steps, seed_rng):
    env = gym.make("Reacher-v5", max_episode_steps=steps)
    successes, returns, finals = 0, [], []
    with torch.no_grad():
        for _ in range(episodes):
            obs, _ = env.reset(seed=int(seed_rng.integers(0, 2**31 - 1)))
            dists, ret = [], 0.0
            for _ in range(steps):
                a = actor.mean(torch.from_numpy(norm(obs)).unsqueeze(0)).numpy()[0]
                obs, _, _, _, _ = env.step(a)
                d = distance(obs)
                dists.append(d)
                ret -= d
            final = float(np.mean(dists[-SUCCESS_WINDOW:]))
            successes += final <= SUCCESS_DISTANCE
            returns.append(ret)
            finals.append(final)
    env.close()
    return {"success_rate": successes / episodes, "mean_return": float(np.mean(returns)), "mean_final_distance": float(np.mean(finals))}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demos", default="demos/reacher.npz")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=1000, help="online training episodes")
    p.add_argument("--episode-steps", type=int, default=50)
    p.add_argument("--offline-steps", type=int, default=25_000)
    p.add_argument("--policy", choices=["gaussian", "tanh_gaussian"], default="gaussian")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256])
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--gamma", type=float, default=0.98)
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--awac-lambda", type=float, default=0.1)
    p.add_argument("--eval-every", type=int, default=50)
    p.add_argument("--eval-episodes", type=int, default=100)
    p.add_argument("--eval-steps", type=int, default=100)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    eval_rng = np.random.default_rng([args.seed, 7])
    os.makedirs(args.out, exist_ok=True)

    demos = np.load(args.demos)
    if str(demos["task"]) != "reacher":
        raise SystemExit(f"{args.demos}: task {demos['task']}, this script runs reacher")
    obs_dim, act_dim = demos["observations"].shape[1], demos["actions"].shape[1]
    mean = demos["observations"].mean(0)
    std = demos["observations"].std(0) + 1e-3

    def norm(o):
        return ((o - mean) / std).astype(np.float32)

    steps_total = len(demos["rewards"]) + args.episodes * args.episode_steps
    buf = Buffer(obs_dim, act_dim, steps_total)
    for s, a, r, s2, term in zip(demos["observations"], demos["actions"], demos["rewards"], demos["next_observations"], demos["terminations"]):
        buf.add(norm(s), a, r, norm(s2), float(term))

    actor = (GaussianActor if args.policy == "gaussian" else TanhGaussianActor)(obs_dim, act_dim, args.hidden)
    critics = [mlp(obs_dim + act_dim, args.hidden, 1) for _ in range(2)]
    targets = [mlp(obs_dim + act_dim, args.hidden, 1) for _ in range(2)]
    for t, c in zip(targets, critics):
        t.load_state_dict(c.state_dict())
        t.requires_grad_(False)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.lr)
    critic_opt = torch.optim.Adam([w for c in critics for w in c.parameters()], lr=args.lr)

    def q(nets, s, a):
        sa = torch.cat([s, a], -1)
        return torch.min(nets[0](sa), nets[1](sa))

    def update():
        s, a, r, s2, d = buf.sample(rng, args.batch)
        with torch.no_grad():
            y = r + args.gamma * (1.0 - d) * q(targets, s2, actor.sample(s2))
        sa = torch.cat([s, a], -1)
        critic_loss = sum(nn.functional.mse_loss(c(sa), y) for c in critics)
        critic_opt.zero_grad()
        critic_loss.backward()
        critic_opt.step()
        with torch.no_grad():
            w = torch.exp((q(critics, s, a) - q(critics, s, actor.sample(s))) / args.awac_lambda).clamp_max(100.0)
        actor_loss = -(w * actor.log_prob(s, a)).mean()
        actor_opt.zero_grad()
        actor_loss.backward()
        actor_opt.step()
        with torch.no_grad():
            for t, c in zip(targets, critics):
                for tp, cp in zip(t.parameters(), c.parameters()):
                    tp.mul_(1.0 - args.tau).add_(cp, alpha=args.tau)

    log = open(os.path.join(args.out, "eval.jsonl"), "w")
    start = time.perf_counter()
    evals = []

    def record(episodes):
        e = {"episodes": episodes, **evaluate(actor, norm, args.eval_episodes, args.eval_steps, eval_rng), "seconds": time.perf_counter() - start}
        evals.append(e)
        log.write(json.dumps(e) + "\n")
        log.flush()
        print(json.dumps(e), flush=True)

    for _ in range(args.offline_steps):
        update()
    record(0)

    env = gym.make("Reacher-v5", max_episode_steps=args.episode_steps)
    for ep in range(1, args.episodes + 1):
        obs, _ = env.reset(seed=int(rng.integers(0, 2**31 - 1)))
        for t in range(args.episode_steps):
            with torch.no_grad():
                a = actor.sample(torch.from_numpy(norm(obs)).unsqueeze(0)).numpy()[0]
            obs2, _, term, _, _ = env.step(a)
            buf.add(norm(obs), a, -distance(obs2), norm(obs2), float(term))
            obs = obs2
            update()
        if ep % args.eval_every == 0:
            record(ep)

    best = max(evals, key=lambda e: e["success_rate"])
    report = {"final": evals[-1], "best": best, "args": vars(args), "torch": torch.__version__, "gymnasium": gym.__version__, "seconds": time.perf_counter() - start}
    with open(os.path.join(args.out, "report.json"), "w") as f:
        json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
