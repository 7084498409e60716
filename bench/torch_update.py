"""Plain PyTorch iQRL update written to the paper's equations: the peer that
`iqrl bench learner` is compared with (BENCHMARKS.md), and the independent oracle that
`learner/tests/agent_oracle.rs` checks one update of ours against.

Eager PyTorch, one update, in the order of the paper's Algorithm 1:
1. the representation loss Eq. (5) over an H-step latent rollout against the momentum
   (EMA) encoder, signed as printed (minimise +sum_h 0.9^h mean_b cos, the default of
   ours and the authors' code) or, with `--loss-sign negative_cosine`, minimise -sum;
   AdamW (PyTorch's default weight decay 0.01), gradient norm clipped at 20, then the
   EMA step of the momentum encoder;
2. the critic loss Eq. (6): n-step target with target-policy smoothing, the minimum of
   the two target critics, Adam, then the Polyak step of the target critics;
3. every second update the actor loss Eq. (7) (minimum of the two critics), Adam, then
   the Polyak step of the target actor.
Replay sampling of B windows from a flat synthetic buffer is included in the timing.

FSQ (Mentzer et al. 2023, as the `vector-quantize-pytorch` package computes it), for
L levels and eps = 1e-3: half_l = (L - 1)(1 + eps)/2, offset = 0.5 for even L else 0,
shift = atanh(offset / half_l), q = round_ste(tanh(x + shift) half_l - offset), code =
q / floor(L/2).

Usage: python bench/torch_update.py [--device cpu|cuda] [--obs 24 --act 6 --latent 512]
       [--hidden 512,512] [--enc-hidden 256] [--updates 50] [--warmup 5] [--threads N]
       [--autocast bf16] [--loss-sign as_printed|negative_cosine] [--serve]
With --autocast bf16 each update runs under `torch.autocast(device, torch.bfloat16)`,
PyTorch's own mixed precision (the second peer of `iqrl bench learner --peer-autocast`).
       python bench/torch_update.py --oracle DIR
Prints one line: `torch_update updates_per_s=<x> device=<d> obs=.. act=.. latent=..`.
With --serve (how `iqrl bench learner --peer` drives it, alternating rounds with its own),
it warms up, prints `ready`, then for each line `N` read from stdin times N updates and
prints that line again; it exits at end of input.
With --oracle it reads sizes and the loss sign from DIR/spec.json and networks, batches
and noise from DIR/in.safetensors (both written by the oracle test), runs one update per batch and
writes the parameters after them and the losses of each update to DIR/out.safetensors
(needs the `safetensors` package).
"""
import argparse
import copy
import json
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def mlp(inp, hidden, out, tanh=False):
    """Linear -> LayerNorm -> Mish for each hidden size, then Linear (then Tanh)."""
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
    def __init__(self, obs, act, latent, levels, horizon, n_step, device,
                 enc_hidden=(256,), hidden=(512, 512), low=None, high=None,
                 loss_sign="as_printed"):
        super().__init__()
        if loss_sign not in ("as_printed", "negative_cosine"):
            raise ValueError(f"loss_sign {loss_sign!r}: expected as_printed or negative_cosine")
        self.rep_sign = 1.0 if loss_sign == "as_printed" else -1.0
        self.d, self.c = latent, len(levels)
        z = latent * self.c
        self.enc = mlp(obs, list(enc_hidden), z)
        self.enc.apply(orthogonal_)
        self.enc_tgt = copy.deepcopy(self.enc).requires_grad_(False)
        self.fsq = FSQ(levels)
        self.dyn = mlp(z + act, list(hidden), z)
        self.pi = mlp(z, list(hidden), act, tanh=True)
        self.pi_tgt = copy.deepcopy(self.pi).requires_grad_(False)
        self.qs = nn.ModuleList([mlp(z + act, list(hidden), 1) for _ in range(2)])
        for q in self.qs:
            q.apply(orthogonal_)
        self.qs_tgt = copy.deepcopy(self.qs).requires_grad_(False)
        low = torch.full((act,), -1.0) if low is None else torch.as_tensor(low, dtype=torch.float32)
        high = torch.full((act,), 1.0) if high is None else torch.as_tensor(high, dtype=torch.float32)
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.register_buffer("scale", (high - low) / 2)
        self.register_buffer("center", (high + low) / 2)
        self.h, self.n, self.gamma, self.tau, self.enc_tau = horizon, n_step, 0.99, 0.005, 0.005
        self.step = 0
        self.to(device)
        self.opt_rep = torch.optim.AdamW(list(self.enc.parameters()) + list(self.dyn.parameters()), lr=1e-4)
        self.opt_q = torch.optim.Adam(self.qs.parameters(), lr=3e-4)
        self.opt_pi = torch.optim.Adam(self.pi.parameters(), lr=3e-4)

    def encode(self, net, o):
        x = net(o)
        return self.fsq(x.view(*x.shape[:-1], self.d, self.c)).flatten(-2)

    def act_of(self, net, z):
        return net(z) * self.scale + self.center

    @staticmethod
    def polyak(src, dst, tau):
        with torch.no_grad():
            for p, tp in zip(src.parameters(), dst.parameters()):
                tp.lerp_(p, tau)

    def update(self, obs, act, valid, ret, disc, boot, noise=None):
        """obs [L+1, B, O], act [L, B, A], valid [L, B] (0 after an episode's end),
        ret [B] n-step return, disc [B] bootstrap discount, boot [B] index of the
        bootstrap observation in 0..L; noise [B, A] standard normal (drawn if None)."""
        self.step += 1
        # Eq. (5): latent consistency over H steps against the momentum encoder,
        # minimising s * sum_h 0.9^h mean_b cos: s = +1 as printed, -1 for the negative
        # cosine (the predictions move towards the targets).
        z = self.encode(self.enc, obs[0])
        with torch.no_grad():
            tgt = self.encode(self.enc_tgt, obs[1 : self.h + 1])
        rep = 0.0
        for h in range(self.h):
            x = z + self.dyn(torch.cat([z, act[h]], -1))
            z = self.fsq(x.view(*x.shape[:-1], self.d, self.c)).flatten(-2)
            cos = F.cosine_similarity(z, tgt[h], dim=-1)
            rep = rep + self.rep_sign * (0.9**h) * (cos * valid[h]).mean()
        self.opt_rep.zero_grad(set_to_none=True)
        rep.backward()
        nn.utils.clip_grad_norm_(list(self.enc.parameters()) + list(self.dyn.parameters()), 20.0)
        self.opt_rep.step()
        self.polyak(self.enc, self.enc_tgt, self.enc_tau)
        # Eq. (6): n-step TD target with policy smoothing, online encoder without grad.
        with torch.no_grad():
            b = torch.arange(obs.shape[1], device=obs.device)
            z0 = self.encode(self.enc, obs[0])
            zn = self.encode(self.enc, obs[boot, b])
            a_n = self.act_of(self.pi_tgt, zn)
            if noise is None:
                noise = torch.randn_like(a_n)
            a_n = a_n + (noise * 0.2).clamp(-0.3, 0.3) * self.scale
            a_n = torch.max(torch.min(a_n, self.high), self.low)
            za = torch.cat([zn, a_n], -1)
            q_t = torch.min(self.qs_tgt[0](za), self.qs_tgt[1](za)).squeeze(-1)
            y = ret + disc * q_t
        za0 = torch.cat([z0, act[0]], -1)
        q_loss = sum(F.mse_loss(q(za0).squeeze(-1), y) for q in self.qs)
        self.opt_q.zero_grad(set_to_none=True)
        q_loss.backward()
        self.opt_q.step()
        self.polyak(self.qs, self.qs_tgt, self.tau)
        # Eq. (7): actor every second update, then its Polyak target.
        pi_loss = None
        if self.step % 2 == 0:
            zap = torch.cat([z0, self.act_of(self.pi, z0)], -1)
            pi_loss = -torch.min(self.qs[0](zap), self.qs[1](zap)).mean()
            self.opt_pi.zero_grad(set_to_none=True)
            pi_loss.backward()
            self.opt_pi.step()
            self.polyak(self.pi, self.pi_tgt, self.tau)
        return rep, q_loss, pi_loss


# --- the oracle mode: our parameter names <-> this module's ---------------------------

def _mlp_names(prefix, hidden):
    """(our name, index in the Sequential, part) of an MLP with `hidden` sizes: block i
    is `prefix.i.linear.*` / `prefix.i.norm.*` (Sequential indices 3i, 3i+1), the last
    layer `prefix.k.*` (index 3k)."""
    out = []
    for i in range(len(hidden)):
        for part in ("weight", "bias"):
            out.append((f"{prefix}.{i}.linear.{part}", 3 * i, part))
            out.append((f"{prefix}.{i}.norm.{part}", 3 * i + 1, part))
    k = len(hidden)
    for part in ("weight", "bias"):
        out.append((f"{prefix}.{k}.{part}", 3 * k, part))
    return out


def _mapping(m, enc_hidden, hidden):
    """(store/name in the oracle file, getter of the parameter tensors) for every
    parameter of `m` (one tensor, or one per critic).
    Critic ensembles are stored as ours: weights [E, in, out], biases [E, 1, out]."""
    plain = [("rep", "encoder", m.enc, enc_hidden), ("rep", "dynamics", m.dyn, hidden),
             ("encoder_target", "encoder", m.enc_tgt, enc_hidden),
             ("actor", "actor", m.pi, hidden), ("actor_target", "actor", m.pi_tgt, hidden)]
    out = []
    for store, prefix, seq, dims in plain:
        for name, idx, part in _mlp_names(prefix, dims):
            out.append((f"{store}/{name}", lambda s=seq, i=idx, p=part: [getattr(s[i], p)]))
    for store, qs in (("critic", m.qs), ("critic_target", m.qs_tgt)):
        for name, idx, part in _mlp_names("critic", hidden):
            out.append((f"{store}/{name}", lambda qs=qs, i=idx, p=part: [getattr(q[i], p) for q in qs]))
    return out


def _to_ours(name, tensors):
    """Per-critic tensors -> our ensemble layout ([E, in, out] / [E, 1, out])."""
    if name.split("/")[0] not in ("critic", "critic_target"):
        return tensors[0]
    if name.endswith(".weight") and ".norm." not in name:
        return torch.stack([t.t() for t in tensors])
    return torch.stack([t.unsqueeze(0) for t in tensors])


def _from_ours(name, t, n):
    if name.split("/")[0] not in ("critic", "critic_target"):
        return [t]
    if name.endswith(".weight") and ".norm." not in name:
        return [t[k].t() for k in range(n)]
    return [t[k, 0] for k in range(n)]


def oracle(folder):
    from safetensors.torch import load_file, save_file

    with open(f"{folder}/spec.json") as f:
        meta = json.load(f)
    tensors = load_file(f"{folder}/in.safetensors")
    torch.manual_seed(0)
    m = IQRL(meta["obs"], meta["act"], meta["latent"], meta["levels"], meta["horizon"],
             meta["n_step"], "cpu", meta["enc_hidden"], meta["hidden"], meta["low"], meta["high"],
             meta["loss_sign"])
    mapping = _mapping(m, meta["enc_hidden"], meta["hidden"])
    with torch.no_grad():
        for name, get in mapping:
            for dst, src in zip(get(), _from_ours(name, tensors[name], 2)):
                dst.copy_(src)
    result = {}
    for u in range(meta["updates"]):
        g = lambda k: tensors[f"batch{u}/{k}"]
        # Ours are batch-major: [B, L+1, O] -> [L+1, B, O].
        rep, q, pi = m.update(g("obs").transpose(0, 1), g("action").transpose(0, 1),
                              g("valid").t(), g("nstep_return"), g("bootstrap_discount"),
                              g("bootstrap_index").long(), g("noise"))
        result[f"loss/rep{u}"] = rep.detach().reshape(1)
        result[f"loss/critic{u}"] = q.detach().reshape(1)
        if pi is not None:
            result[f"loss/actor{u}"] = pi.detach().reshape(1)
    for name, get in mapping:
        result[name] = _to_ours(name, [t.detach() for t in get()]).contiguous()
    save_file(result, f"{folder}/out.safetensors")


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
    ap.add_argument("--hidden", default="512,512", help="hidden sizes of dynamics, actor, critics")
    ap.add_argument("--enc-hidden", default="256", help="hidden sizes of the encoder")
    ap.add_argument("--autocast", choices=["none", "bf16"], default="none")
    ap.add_argument("--loss-sign", choices=["as_printed", "negative_cosine"], default="as_printed")
    ap.add_argument("--serve", action="store_true")
    ap.add_argument("--oracle", metavar="DIR")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.oracle:
        oracle(a.oracle)
        return
    dev = torch.device(a.device)
    torch.manual_seed(0)
    sizes = lambda text: [int(v) for v in text.split(",") if v]
    agent = IQRL(a.obs, a.act, a.latent, [8, 8], a.horizon, a.n_step, dev,
                 sizes(a.enc_hidden), sizes(a.hidden), loss_sign=a.loss_sign)
    if a.autocast == "bf16":
        plain_update = agent.update

        def update(*args):
            with torch.autocast(dev.type, dtype=torch.bfloat16):
                return plain_update(*args)

        agent.update = update
    L = max(a.horizon, a.n_step)
    buf_o = torch.randn(a.buffer, a.obs, device=dev)
    buf_a = torch.rand(a.buffer, a.act, device=dev) * 2 - 1
    buf_r = torch.rand(a.buffer, device=dev)
    steps = torch.arange(L + 1, device=dev)
    # No episode ends in the synthetic buffer: every window is whole, the n-step
    # return is sum_k gamma^k r_k and the bootstrap is o_{t+n} with discount gamma^n.
    discounts = agent.gamma ** torch.arange(a.n_step, device=dev, dtype=torch.float32)
    valid = torch.ones(L, a.batch, device=dev)
    disc = torch.full((a.batch,), agent.gamma**a.n_step, device=dev)
    boot = torch.full((a.batch,), a.n_step, device=dev, dtype=torch.long)

    def sample():
        i = torch.randint(0, a.buffer - L - 1, (a.batch,), device=dev)
        idx = i[None, :] + steps[:, None]
        ret = (discounts[:, None] * buf_r[idx[: a.n_step]]).sum(0)
        return buf_o[idx], buf_a[idx[:-1]], valid, ret, disc, boot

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
              f"latent={a.latent} batch={a.batch} autocast={a.autocast} gpu_mem_mib={mem:.0f}", flush=True)

    if not a.serve:
        timed(a.updates)
        return
    print("ready", flush=True)
    for line in sys.stdin:
        if line.strip():
            timed(int(line))


if __name__ == "__main__":
    main()
