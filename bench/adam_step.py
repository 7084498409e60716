"""Time of one Adam(W) step over iQRL-sized parameters (walker-walk sizes: critics,
dynamics, encoder; 3.2M parameters), torch.optim.AdamW's default CPU path vs fused=True.
The figure BENCHMARKS.md quotes for why the learner steps with the fused kernel.

Usage: python bench/adam_step.py   Prints one line per variant: `fused=<bool> ms_per_step=<x>`.
"""
import time

import torch

SHAPES = [(512, 1030), (512,), (512,), (512,), (512, 512), (512,), (512,), (512,), (1, 512), (1,)] * 2 + [
    (512, 1030), (512, 512), (1024, 512), (256, 24), (1024, 256)]

for fused in (False, True):
    params = [torch.randn(s, requires_grad=True) for s in SHAPES]
    for p in params:
        p.grad = torch.randn_like(p)
    opt = torch.optim.AdamW(params, lr=1e-4, fused=fused)
    for _ in range(5):
        opt.step()
    t0 = time.perf_counter()
    for _ in range(50):
        opt.step()
    n = sum(p.numel() for p in params) / 1e6
    print(f"fused={fused} ms_per_step={(time.perf_counter() - t0) / 50 * 1e3:.2f} params_millions={n:.2f}")
