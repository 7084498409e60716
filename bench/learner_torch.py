"""Plain PyTorch iQRL update at the same sizes as `iqrl bench learner`, for a same-machine
ratio (the authors' code is PyTorch eager in this style). Not the authors' code: a
straightforward eager re-statement of one update (Eq. 5-7) with replay sampling by
random indices into preallocated tensors.

usage: learner_torch.py OBS ACT LATENT_D UPDATES  -> prints updates/s
"""
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

obs_dim, act_dim, d, n_updates = (int(x) for x in sys.argv[1:5])
levels = torch.tensor([8, 8])
c = len(levels)
D = d * c
B, H, hid = 256, 5, 512


def mlp(i, dims, o):
    layers = []
    for h in dims:
        layers += [nn.Linear(i, h), nn.LayerNorm(h), nn.Mish()]
        i = h
    layers.append(nn.Linear(i, o))
    return nn.Sequential(*layers)


def fsq(x):
    v = x.view(*x.shape[:-1], d, c)
    half_l = (levels - 1) * (1 + 1e-3) / 2
    offset = torch.where(levels % 2 == 0, 0.5, 0.0)
    shift = torch.atanh(offset / half_l)
    b = torch.tanh(v + shift) * half_l - offset
    q = b + (b.round() - b).detach()
    return (q / (levels // 2)).view(*x.shape)


enc = mlp(obs_dim, [256], D)
enc_t = mlp(obs_dim, [256], D)
enc_t.load_state_dict(enc.state_dict())
dyn = mlp(D + act_dim, [hid, hid], D)
pi, pi_t = mlp(D, [hid, hid], act_dim), mlp(D, [hid, hid], act_dim)
pi_t.load_state_dict(pi.state_dict())
q1, q2 = mlp(D + act_dim, [hid, hid], 1), mlp(D + act_dim, [hid, hid], 1)
q1t, q2t = mlp(D + act_dim, [hid, hid], 1), mlp(D + act_dim, [hid, hid], 1)
q1t.load_state_dict(q1.state_dict())
q2t.load_state_dict(q2.state_dict())
opt_rep = torch.optim.AdamW(list(enc.parameters()) + list(dyn.parameters()), lr=1e-4, weight_decay=0.0)
opt_q = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=3e-4)
opt_pi = torch.optim.Adam(pi.parameters(), lr=3e-4)

N = 10_000
O = torch.randn(N, obs_dim)
A = torch.rand(N, act_dim) * 2 - 1
R = torch.rand(N)


def soft(t, o, tau):
    with torch.no_grad():
        for a, b in zip(t.parameters(), o.parameters()):
            a.lerp_(b, tau)


def update(i):
    idx = torch.randint(0, N - H - 1, (B,))
    win = idx[:, None] + torch.arange(H + 1)
    o, a, r = O[win], A[win[:, :H]], R[win[:, :H]]
    z = fsq(enc(o[:, 0]))
    with torch.no_grad():
        zt = fsq(enc_t(o[:, 1:].reshape(B * H, -1))).view(B, H, D)
    loss = 0.0
    for h in range(H):
        z = fsq(z + dyn(torch.cat([z, a[:, h]], -1)))
        loss = loss - 0.9**h * F.cosine_similarity(z, zt[:, h], dim=-1).mean()
    opt_rep.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(list(enc.parameters()) + list(dyn.parameters()), 20)
    opt_rep.step()
    soft(enc_t, enc, 0.005)
    with torch.no_grad():
        z0, z1 = fsq(enc(o[:, 0])), fsq(enc(o[:, 1]))
        an = (torch.tanh(pi_t(z1)) + (torch.randn(B, act_dim) * 0.2).clamp(-0.3, 0.3)).clamp(-1, 1)
        x = torch.cat([z1, an], -1)
        y = r[:, 0:1] + 0.99 * torch.min(q1t(x), q2t(x))
    x = torch.cat([z0, a[:, 0]], -1)
    lq = F.mse_loss(q1(x), y) + F.mse_loss(q2(x), y)
    opt_q.zero_grad()
    lq.backward()
    opt_q.step()
    if i % 2 == 0:
        x = torch.cat([z0, torch.tanh(pi(z0))], -1)
        lp = -torch.min(q1(x), q2(x)).mean()
        opt_pi.zero_grad()
        lp.backward()
        opt_pi.step()
        soft(pi_t, pi, 0.005)
        soft(q1t, q1, 0.005)
        soft(q2t, q2, 0.005)


for i in range(3):
    update(i)
t = time.time()
for i in range(n_updates):
    update(i)
print(f"{n_updates / (time.time() - t):.3f}")
