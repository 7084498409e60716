"""Plain PyTorch iQRL update written to the paper's equations: the peer that
`iqrl bench learner` is compared with (BENCHMARKS.md).

Eager PyTorch, one update = representation loss Eq. (5) over an H-step latent rollout
with an EMA target encoder, critic loss Eq. (6) with n-step targets and policy
smoothing, actor loss Eq. (7) every second update, Polyak targets; replay sampling of
B windows from a flat buffer included, as the authors' code does it.

Usage: python bench/torch_update.py [--device cpu|cuda] [--obs 24 --act 6 --latent 512]
       [--updates 50] [--warmup 5] [--threads N] [--serve]
Prints one line: `torch_update updates_per_s=<x> device=<d> obs=.. act=.. latent=..`.
With --serve (how `iqrl bench learner --peer` drives it, alternating rounds with its own),
it warms up, prints `ready`, then for each line `N` read from stdin times N updates and
prints that line again; it exits at end of input.
"""
import argparse
import copy
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def mlp(inp, hidden, out, tanh=False):
    layers, d = [], inp
    for h in hidden:
        layers += [nn.Linear(d, h), nn.LayerNorm(h), nn.Mish()]
        d = h
    layers.append(nn.Linear(d, out))
    if tanh:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def orthogonal_(m):
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight)
        nn.init.zeros_(m.bias)


class FSQ(nn.Module):
    """REFERENCE.md section 1."""

    def __init__(self, levels, eps=1e-3):
        super().__init__()
        lv = torch.tensor(levels, dtype=torch.float32)
        self.register_buffer("half_l", (lv - 1) * (1 + eps) / 2)
        self.register_buffer("offset", torch.where(lv % 2 == 0, 0.5, 0.0))
        self.register_buffer("shift", torch.atanh(self.offset / self.half_l))
        self.register_buffer("half_width", torch.floor(lv / 2))

    def forward(self, x):  # [..., d, c]
        b = torch.tanh(x + self.shift) * self.half_l - self.offset
        q = b + (torch.round(b) - b).detach()
        return q / self.half_width


class IQRL(nn.Module):
    def __init__(self, obs, act, latent, levels, batch, horizon, n_step, device):
        super().__init__()
        self.d, self.c = latent, len(levels)
        z = latent * self.c
        self.enc = mlp(obs, [256], z)
        self.enc.apply(orthogonal_)
        self.enc_tgt = copy.deepcopy(self.enc).requires_grad_(False)
        self.fsq = FSQ(levels)
        self.dyn = mlp(z + act, [512, 512], z)
        self.pi = mlp(z, [512, 512], act, tanh=True)
        self.pi_tgt = copy.deepcopy(self.pi).requires_grad_(False)
        self.qs = nn.ModuleList([mlp(z + act, [512, 512], 1) for _ in range(2)])
        for q in self.qs:
            q.apply(orthogonal_)
        self.qs_tgt = copy.deepcopy(self.qs).requires_grad_(False)
        self.opt_rep = torch.optim.AdamW(list(self.enc.parameters()) + list(self.dyn.parameters()), lr=1e-4)
        self.opt_q = torch.optim.Adam(self.qs.parameters(), lr=3e-4)
        self.opt_pi = torch.optim.Adam(self.pi.parameters(), lr=3e-4)
        self.h, self.n, self.gamma, self.tau = horizon, n_step, 0.99, 0.005
        self.step = 0
        self.to(device)

    def encode(self, net, o):
        x = net(o)
        return self.fsq(x.view(*x.shape[:-1], self.d, self.c)).flatten(-2)

    def update(self, obs, act, rew, done):
        # obs [L+1, B, O], act [L, B, A], rew [L, B], done [L, B]
        self.step += 1
        # Eq. (5): latent consistency over H steps against the momentum encoder.
        z = self.encode(self.enc, obs[0])
        with torch.no_grad():
            tgt = self.encode(self.enc_tgt, obs[1 : self.h + 1])
        mask = torch.ones_like(done[0])
        rep = 0.0
        for h in range(self.h):
            x = z + self.dyn(torch.cat([z, act[h]], -1))
            z = self.fsq(x.view(*x.shape[:-1], self.d, self.c)).flatten(-2)
            cos = F.cosine_similarity(z, tgt[h], dim=-1)
            rep = rep - (0.9**h) * (cos * mask).mean()
            mask = mask * (1 - done[h])
        self.opt_rep.zero_grad(set_to_none=True)
        rep.backward()
        nn.utils.clip_grad_norm_(list(self.enc.parameters()) + list(self.dyn.parameters()), 20.0)
        self.opt_rep.step()
        # Eq. (6): n-step TD target with policy smoothing, online encoder without grad.
        with torch.no_grad():
            zs = self.encode(self.enc, obs[: self.n + 1])
            ret = torch.zeros_like(rew[0])
            disc = torch.ones_like(rew[0])
            for k in range(self.n):
                ret = ret + disc * rew[k]
                disc = disc * self.gamma * (1 - done[k])
            zn = zs[self.n]
            a_n = self.pi_tgt(zn)
            a_n = (a_n + (torch.randn_like(a_n) * 0.2).clamp(-0.3, 0.3)).clamp(-1, 1)
            za = torch.cat([zn, a_n], -1)
            q_t = torch.min(self.qs_tgt[0](za), self.qs_tgt[1](za)).squeeze(-1)
            y = ret + disc * q_t
        z0 = zs[0]
        za0 = torch.cat([z0, act[0]], -1)
        q_loss = sum(F.mse_loss(q(za0).squeeze(-1), y) for q in self.qs)
        self.opt_q.zero_grad(set_to_none=True)
        q_loss.backward()
        self.opt_q.step()
        # Eq. (7): actor every second update, then Polyak targets.
        if self.step % 2 == 0:
            a = self.pi(z0)
            zap = torch.cat([z0, a], -1)
            pi_loss = -torch.min(self.qs[0](zap), self.qs[1](zap)).mean()
            self.opt_pi.zero_grad(set_to_none=True)
            pi_loss.backward()
            self.opt_pi.step()
            with torch.no_grad():
                for src, dst in ((self.qs, self.qs_tgt), (self.pi, self.pi_tgt), (self.enc, self.enc_tgt)):
                    for p, tp in zip(src.parameters(), dst.parameters()):
                        tp.lerp_(p, self.tau)
        return rep, q_loss


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--obs", type=int, default=24)
    ap.add_argument("--act", type=int, default=6)
    ap.add_argument("--latent", type=int, default=512)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--horizon", type=int, default=5)
    ap.add_argument("--n-step", type=int, default=1)
    ap.add_argument("--buffer", type=int, default=100_000)
    ap.add_argument("--updates", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--serve", action="store_true")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    torch.manual_seed(0)
    agent = IQRL(a.obs, a.act, a.latent, [8, 8], a.batch, a.horizon, a.n_step, dev)
    L = max(a.horizon, a.n_step)
    buf_o = torch.randn(a.buffer, a.obs, device=dev)
    buf_a = torch.rand(a.buffer, a.act, device=dev) * 2 - 1
    buf_r = torch.rand(a.buffer, device=dev)
    buf_d = torch.zeros(a.buffer, device=dev)
    steps = torch.arange(L + 1, device=dev)

    def sample():
        i = torch.randint(0, a.buffer - L - 1, (a.batch,), device=dev)
        idx = i[None, :] + steps[:, None]
        return buf_o[idx], buf_a[idx[:-1]], buf_r[idx[:-1]], buf_d[idx[:-1]]

    for _ in range(a.warmup):
        agent.update(*sample())

    def timed(n):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(n):
            agent.update(*sample())
        if dev.type == "cuda":
            torch.cuda.synchronize()
        dt = time.perf_counter() - t0
        mem = torch.cuda.max_memory_allocated() / 2**20 if dev.type == "cuda" else 0
        print(f"torch_update updates_per_s={n / dt:.2f} device={a.device} obs={a.obs} act={a.act} "
              f"latent={a.latent} batch={a.batch} gpu_mem_mib={mem:.0f}", flush=True)

    if not a.serve:
        timed(a.updates)
        return
    print("ready", flush=True)
    for line in sys.stdin:
        if line.strip():
            timed(int(line))


if __name__ == "__main__":
    main()
