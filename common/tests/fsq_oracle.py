"""Oracle for common/tests/fsq_oracle.rs: vector_quantize_pytorch.FSQ on given inputs.

usage: fsq_oracle.py IN OUT_CODES OUT_INDICES N D L1,L2,...
IN holds N*D*C float32 (little-endian) viewed as (N, D, C); the outputs are the FSQ
codes (N, D, C) as float32 and the indices (N, D) as int64.
"""
import sys

import numpy as np
import torch
from vector_quantize_pytorch import FSQ

src, out_codes, out_idx, n, d, levels = sys.argv[1:]
levels = [int(x) for x in levels.split(",")]
n, d, c = int(n), int(d), len(levels)
x = torch.from_numpy(np.fromfile(src, dtype="<f4").reshape(n, d, c))
fsq = FSQ(levels=levels)
codes, indices = fsq(x)
codes.detach().numpy().astype("<f4").tofile(out_codes)
indices.detach().numpy().astype("<i8").tofile(out_idx)
