"""Plain TD3 (Fujimoto et al. 2018) on Gymnasium's InvertedPendulum-v5, with the settings
`tests/learning_gym.rs` gives iqrl, as a peer for what these settings can learn at all
(BENCHMARKS.md, "InvertedPendulum: lasting learning needs n-step targets").

No representation learning: the actor and the twin critics read the observation. Same
sizes and schedule as the test: MLPs [128, 128] (Linear -> LayerNorm -> Mish, as iqrl's),
batch 128, Adam lr 3e-4, gamma 0.99, tau 0.005, policy noise 0.2 clipped at 0.3, the actor
and its target every second update, UTD 1; 20 episodes of uniform random actions, then
Gaussian exploration whose std falls linearly from 1.0 to 0.1 over 30 episodes; every 10
episodes (and at the end) 5 deterministic evaluation episodes. n-step targets sum up to n
rewards of the same episode, stop at a termination (no bootstrap) and bootstrap with
gamma^k from the k-th next observation otherwise. A truncation at 1000 steps bootstraps.

Usage: python bench/td3_pendulum.py --seed 1 [--env-steps 12000] [--n-step 1]
Prints one line per evaluation: `eval,<env_step>,<episode>,<mean return>,<updates>`.
"""

import argparse
import copy

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn

GAMMA, TAU, BATCH = 0.99, 0.005, 128


def mlp(inp, out):
    return nn.Sequential(
        nn.Linear(inp, 128), nn.LayerNorm(128), nn.Mish(),
        nn.Linear(128, 128), nn.LayerNorm(128), nn.Mish(),
        nn.Linear(128, out),
    )


def polyak(net, target):
    for p, t in zip(net.parameters(), target.parameters()):
        t.data.lerp_(p.data, TAU)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--env-steps", type=int, default=12000)
    ap.add_argument("--n-step", type=int, default=1)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    torch.set_num_threads(1)
    env, eval_env = gym.make("InvertedPendulum-v5"), gym.make("InvertedPendulum-v5")
    od, ad = env.observation_space.shape[0], env.action_space.shape[0]
    high = float(env.action_space.high[0])
    actor = nn.Sequential(mlp(od, ad), nn.Tanh())
    critics = nn.ModuleList([mlp(od + ad, 1), mlp(od + ad, 1)])
    actor_t, critics_t = copy.deepcopy(actor), copy.deepcopy(critics)
    actor_opt = torch.optim.Adam(actor.parameters(), 3e-4)
    critic_opt = torch.optim.Adam(critics.parameters(), 3e-4)

    cap = args.env_steps + 1
    obs, act = np.zeros((cap, od), np.float32), np.zeros((cap, ad), np.float32)
    rew, nxt = np.zeros(cap, np.float32), np.zeros((cap, od), np.float32)
    term, episode_of = np.zeros(cap, bool), np.zeros(cap, np.int64)
    n = episode = updates = 0

    def evaluate():
        returns = []
        for i in range(5):
            o, _ = eval_env.reset(seed=10_000 + 10 * episode + i)
            done, total = False, 0.0
            while not done:
                with torch.no_grad():
                    a = actor(torch.as_tensor(o, dtype=torch.float32)).numpy()
                o, r, te, tr, _ = eval_env.step(a * high)
                total, done = total + r, te or tr
            returns.append(total)
        print(f"eval,{n},{episode},{np.mean(returns):.1f},{updates}", flush=True)

    def batch():
        """B windows of up to n transitions of one episode: (o, a, sum of rewards,
        bootstrap observation, bootstrap factor gamma^k or 0 after a termination)."""
        i = np.random.randint(0, n, BATCH)
        ret, last = rew[i].copy(), i.copy()
        factor = np.full(BATCH, GAMMA, np.float32)
        ended = term[i].copy()
        going = ~ended
        for k in range(1, args.n_step):
            j = i + k
            going &= j < n
            going[going] &= episode_of[j[going]] == episode_of[i[going]]
            ret[going] += GAMMA**k * rew[j[going]]
            last[going] = j[going]
            factor[going] = GAMMA ** (k + 1)
            ended[going] = term[j[going]]
            going &= ~ended
        factor[ended] = 0.0
        t = lambda x: torch.as_tensor(x)  # noqa: E731
        return t(obs[i]), t(act[i]), t(ret), t(nxt[last]), t(factor)

    def update():
        nonlocal updates
        o, a, ret, o2, factor = batch()
        with torch.no_grad():
            noise = (0.2 * torch.randn_like(a)).clamp(-0.3, 0.3)
            a2 = (actor_t(o2) + noise).clamp(-1, 1)
            x2 = torch.cat([o2, a2], 1)
            y = ret + factor * torch.min(critics_t[0](x2), critics_t[1](x2)).squeeze(1)
        x = torch.cat([o, a], 1)
        loss = sum(((q(x).squeeze(1) - y) ** 2).mean() for q in critics)
        critic_opt.zero_grad()
        loss.backward()
        critic_opt.step()
        polyak(critics, critics_t)
        updates += 1
        if updates % 2 == 0:
            pi_loss = -critics[0](torch.cat([o, actor(o)], 1)).mean()
            actor_opt.zero_grad()
            pi_loss.backward()
            actor_opt.step()
            polyak(actor, actor_t)

    o, _ = env.reset(seed=args.seed)
    while n < args.env_steps:
        if episode < 20:
            a = np.random.uniform(-1, 1, ad)
        else:
            std = max(0.1, 1.0 - 0.9 * (episode - 20) / 30)
            with torch.no_grad():
                a = actor(torch.as_tensor(o, dtype=torch.float32)).numpy()
            a = np.clip(a + std * np.random.randn(ad), -1, 1)
        o2, r, te, tr, _ = env.step(a * high)
        obs[n], act[n], rew[n], nxt[n], term[n], episode_of[n] = o, a, r, o2, te, episode
        n, o = n + 1, o2
        if episode >= 20:
            update()
        if te or tr:
            episode += 1
            o, _ = env.reset()
            if episode % 10 == 0:
                evaluate()
    evaluate()


if __name__ == "__main__":
    main()
