"""The plain-Python side of `iqrl bench env`: K dm_control environments stepped in a
loop as a Python user would (action repeat, reward sum, flatten to float32), with the
same fixed action pattern and the same seeds as the Rust side.

Usage: env_plain.py DOMAIN TASK SEEDS(comma separated) REPEAT STEPS LOW HIGH
(LOW/HIGH: comma-separated float32 action bounds). Prints one JSON line.
"""

import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "disabled")

import numpy as np  # noqa: E402
from dm_control import suite  # noqa: E402

from action_pattern import actions  # noqa: E402 (bench/ is the script's folder)


def main():
    domain, task, seeds, repeat, steps, low, high = sys.argv[1:8]
    seeds = [int(s) for s in seeds.split(",")]
    repeat, steps = int(repeat), int(steps)
    low = np.array([float(x) for x in low.split(",")], dtype=np.float32).astype(np.float64)
    high = np.array([float(x) for x in high.split(",")], dtype=np.float32).astype(np.float64)
    envs = [suite.load(domain, task, task_kwargs={"random": s}) for s in seeds]
    k = len(envs)
    obs = np.zeros((k, sum(int(np.prod(v.shape)) for v in envs[0].observation_spec().values())), np.float32)
    reward = np.zeros(k, np.float32)
    for i, e in enumerate(envs):
        obs[i] = np.concatenate([np.ravel(v) for v in e.reset().observation.values()])
    checksum = 0.0
    start = time.perf_counter()
    for t in range(steps):
        act = actions(t, k, low, high).astype(np.float64)
        ended = False
        for i, e in enumerate(envs):
            r = 0.0
            for _ in range(repeat):
                ts = e.step(act[i])
                r += ts.reward
                if ts.last():
                    break
            reward[i] = r
            obs[i] = np.concatenate([np.ravel(v) for v in ts.observation.values()])
            ended = ended or ts.last()
        checksum += sum(float(x) for x in reward)  # sequential f64, as the Rust side
        if ended:
            for i, e in enumerate(envs):
                obs[i] = np.concatenate([np.ravel(v) for v in e.reset().observation.values()])
    elapsed = time.perf_counter() - start
    print(json.dumps({"elapsed_s": elapsed, "agent_steps": steps * k, "checksum": checksum}))


if __name__ == "__main__":
    main()
