"""One matrix product in float32 and in bfloat16 on this machine's CPU (or `--device cuda`):
whether the hardware has fast bf16 units (`system.precision = "auto"` asks the same).

Usage: python bench/matmul_kinds.py [--threads 1] [--device cpu] [--m 1536 --k 512 --n 512]
Prints one line per kind: `matmul kind=.. ms=.. gflops=..`.
"""
import argparse
import time

import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--m", type=int, default=1536)
    ap.add_argument("--k", type=int, default=512)
    ap.add_argument("--n", type=int, default=512)
    ap.add_argument("--iters", type=int, default=10)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    for kind in (torch.float32, torch.bfloat16):
        x = torch.randn(a.m, a.k, device=dev, dtype=kind)
        y = torch.randn(a.k, a.n, device=dev, dtype=kind)
        for _ in range(2):
            x @ y
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(a.iters):
            x @ y
        if dev.type == "cuda":
            torch.cuda.synchronize()
        dt = (time.perf_counter() - t0) / a.iters
        print(f"matmul kind={str(kind).split('.')[-1]} m={a.m} k={a.k} n={a.n} "
              f"ms={dt * 1e3:.2f} gflops={2 * a.m * a.k * a.n / dt / 1e9:.1f}", flush=True)


if __name__ == "__main__":
    main()
