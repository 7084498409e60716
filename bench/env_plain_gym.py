"""The plain-Python side of `iqrl bench env` for Gymnasium and custom environments: K
environments stepped in a loop as a Python user would (reset(seed=s) once, action
repeat, reward sum, flatten to float32, each env reset on its own when its episode
ends), with the same fixed action pattern and the same seeds as the Rust side.

Usage: env_plain_gym.py KIND NAME SEEDS(comma separated) REPEAT STEPS LOW HIGH
KIND: gym (NAME a Gymnasium id) or py (NAME module:function or file.py:function, called
with seed= and render_mode= where it takes them). LOW/HIGH: comma-separated float32
action bounds. Prints one JSON line. Gymnasium-style environments only.
"""

import importlib
import importlib.util
import inspect
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "disabled")

import numpy as np  # noqa: E402

from action_pattern import actions  # noqa: E402 (bench/ is the script's folder)


def make(kind, name, seed):
    if kind == "gym":
        import gymnasium

        return gymnasium.make(name)
    where, _, fn = name.rpartition(":")
    if where.endswith(".py") or "/" in where:
        spec = importlib.util.spec_from_file_location("plain_env", os.path.abspath(where))
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    else:
        sys.path.append(os.getcwd())
        module = importlib.import_module(where)
    factory = getattr(module, fn)
    params = inspect.signature(factory).parameters
    kwargs = {"seed": seed} if "seed" in params else {}
    return factory(**kwargs)


def flat(obs):
    if isinstance(obs, dict):
        return np.concatenate([np.asarray(obs[k], dtype=np.float64).ravel() for k in obs])
    return np.asarray(obs, dtype=np.float64).ravel()


def main():
    kind, name, seeds, repeat, steps, low, high = sys.argv[1:8]
    seeds = [int(s) for s in seeds.split(",")]
    repeat, steps = int(repeat), int(steps)
    low = np.array([float(x) for x in low.split(",")], dtype=np.float32)
    high = np.array([float(x) for x in high.split(",")], dtype=np.float32)
    envs = [make(kind, name, s) for s in seeds]
    k = len(envs)
    obs = [flat(e.reset(seed=s)[0]).astype(np.float32) for e, s in zip(envs, seeds)]
    reward = np.zeros(k, np.float32)
    checksum = 0.0
    start = time.perf_counter()
    for t in range(steps):
        act = actions(t, k, low, high)
        for i, e in enumerate(envs):
            r = 0.0
            for _ in range(repeat):
                o, x, terminated, truncated, _ = e.step(act[i])
                r += float(x)
                if terminated or truncated:
                    break
            reward[i] = r
            obs[i] = flat(o).astype(np.float32)
            if terminated or truncated:
                obs[i] = flat(e.reset()[0]).astype(np.float32)
        checksum += sum(float(x) for x in reward)  # sequential f64, as the Rust side
    elapsed = time.perf_counter() - start
    print(json.dumps({"elapsed_s": elapsed, "agent_steps": steps * k, "checksum": checksum}))


if __name__ == "__main__":
    main()
