"""The fixed action pattern both plain-Python loops of `iqrl bench env` step with
(env_plain.py, env_plain_gym.py), the same as the Rust side's (src/cmd/bench/env.rs)."""

import numpy as np

GOLDEN = 0.6180339887498949


def actions(t, k, low, high):
    """Action batch of step t for k envs: a golden-ratio sweep of [low, high] per
    dimension, float32, clipped to the bounds."""
    a = low.size
    idx = np.arange(t * k * a, (t + 1) * k * a, dtype=np.float64)
    frac = (idx * GOLDEN) % 1.0
    return np.clip((low + (high - low) * frac.reshape(k, a)).astype(np.float32), low, high)
