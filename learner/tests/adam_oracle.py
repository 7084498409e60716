"""Oracle for learner/tests/adam_oracle.rs: torch.optim.AdamW (the plain for-loop
implementation, foreach=False, fused=False) and torch.nn.utils.clip_grad_norm_ over the
same parameters and gradients the Rust test used.

argv: spec.json in.bin out.bin. spec: {"shapes": [[..], ..], "steps": S, "lr": .., "wd": ..,
"clip": max_norm or 0}. in.bin: float32 initial parameters,
then for each step the gradients of every parameter.
out.bin: float32 final parameters, then the S gradient norms before clipping.
"""
import json
import sys

import numpy as np
import torch

spec = json.load(open(sys.argv[1]))
data = np.fromfile(sys.argv[2], dtype=np.float32)
shapes = [tuple(s) for s in spec["shapes"]]
sizes = [int(np.prod(s)) for s in shapes]
pos = 0


def take(shape, size):
    global pos
    t = torch.from_numpy(data[pos : pos + size].copy()).view(shape)
    pos += size
    return t


params = [take(s, n).requires_grad_(True) for s, n in zip(shapes, sizes)]
opt = torch.optim.AdamW(params, lr=spec["lr"], weight_decay=spec["wd"], foreach=False, fused=False)
norms = []
for step in range(spec["steps"]):
    for i, (s, n) in enumerate(zip(shapes, sizes)):
        g = take(s, n)
        params[i].grad = g
    if spec["clip"] > 0:
        norms.append(float(torch.nn.utils.clip_grad_norm_(params, spec["clip"])))
    else:
        norms.append(0.0)
    opt.step()
out = np.concatenate([p.detach().numpy().ravel() for p in params] + [np.array(norms, dtype=np.float32)])
out.astype(np.float32).tofile(sys.argv[3])
