"""Does training S seeds as one batched network pay? A measurement before building it.

For S independent copies of an iQRL-sized MLP block (Linear -> LayerNorm -> Mish, `--layers`
layers of width `--width`, batch `--batch`), times one forward + backward:
- `separate`: the S copies one after another (what S single-seed agents in one process do);
- `batched`: one network whose weights carry a leading seed dimension, each layer one
  `torch.bmm` over all seeds (what a seed-batched learner would do);
- `one`: a single copy (the cost of one seed).
S single-seed processes sharing the cores cost about S x `one` at 1/S of the threads each,
so `separate` is the figure to beat. Prints `seed_batching ... separate_ms=.. batched_ms=..
one_ms=.. gain=separate/batched`.

Usage: python bench/seed_batching.py [--seeds 4] [--threads N] [--device cpu|cuda]
"""
import argparse
import time

import torch
import torch.nn.functional as F


def block(x, ws, width):
    for w in ws:
        x = F.mish(F.layer_norm(x @ w if x.dim() == 2 else torch.bmm(x, w), (width,)))
    return x


def timed(f, device, n):
    for _ in range(3):
        f()
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(n):
        f()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) / n * 1e3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--layers", type=int, default=6)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--iters", type=int, default=30)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    s, d, b, n = a.seeds, a.width, a.batch, a.layers
    w = lambda *shape: (torch.randn(*shape, device=dev) / d**0.5).requires_grad_(True)
    separate_ws = [[w(d, d) for _ in range(n)] for _ in range(s)]
    batched_ws = [w(s, d, d) for _ in range(n)]
    xs = [torch.randn(b, d, device=dev) for _ in range(s)]
    xb = torch.randn(s, b, d, device=dev)

    def separate():
        sum(block(x, ws, d).square().mean() for x, ws in zip(xs, separate_ws)).backward()

    def batched():
        block(xb, batched_ws, d).square().mean(dim=(1, 2)).sum().backward()

    def one():
        block(xs[0], separate_ws[0], d).square().mean().backward()

    sep, bat, single = (timed(f, dev, a.iters) for f in (separate, batched, one))
    print(f"seed_batching device={a.device} threads={torch.get_num_threads()} seeds={s} "
          f"width={d} layers={n} batch={b} separate_ms={sep:.2f} batched_ms={bat:.2f} "
          f"one_ms={single:.2f} gain={sep / bat:.2f}", flush=True)


if __name__ == "__main__":
    main()
