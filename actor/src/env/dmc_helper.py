"""The Python half of iqrl's dm_control environments (run inside the actor's embedded
interpreter; see actor/src/env.rs).

One call per batch step: K environments are stepped with action repeat and their
observations flattened into one contiguous float32 buffer, so the Rust side crosses
into Python once per agent step, not K x keys times. An environment whose episode has
ended is parked (not stepped, reward 0, both flags 0) until reset() or reset_some().

Flattening: the observation OrderedDict's own key order (the order the task's
get_observation inserts them, which is also what the authors' flatten uses), each
value raveled in C order, float64 -> float32 by numpy rounding.
"""

import json

import numpy as np
from absl import logging as absl_logging
from dm_control import suite
from iqrl_batch_buffers import LockstepBuffers

# MuJoCo's model-compiler deprecation notices (cheetah: settotalmass) are noise here.
absl_logging.set_verbosity(absl_logging.ERROR)


def _load(domain, task, seed):
    kwargs = {} if seed is None else {"random": int(seed)}
    return suite.load(domain, task, task_kwargs=kwargs)


def _obs_layout(env):
    return [(k, tuple(int(d) for d in v.shape)) for k, v in env.observation_spec().items()]


def spec(domain, task):
    """Sizes and bounds of one task, read from dm_control's own specs."""
    return _spec_of(_load(domain, task, 0), domain, task)


def _spec_of(env, domain, task):
    layout = _obs_layout(env)
    act = env.action_spec()
    if len(act.shape) != 1:
        raise ValueError(f"action spec of {domain}-{task} is not a vector: {act.shape}")
    low = np.broadcast_to(act.minimum, act.shape).astype(np.float64)
    high = np.broadcast_to(act.maximum, act.shape).astype(np.float64)
    return {
        "obs_keys": [k for k, _ in layout],
        "obs_shapes": [list(s) for _, s in layout],
        "obs_dim": int(sum(int(np.prod(s)) for _, s in layout)),
        "action_dim": int(act.shape[0]),
        "action_low": [float(x) for x in low],
        "action_high": [float(x) for x in high],
        "step_limit": float(env._step_limit),
    }


def specs(names):
    """spec() of many tasks in one call (for `iqrl tasks`)."""
    return [spec(d, t) for d, t in names]


class Batch(LockstepBuffers):
    """K environments of one task, stepped in lockstep."""

    def __init__(self, domain, task, seeds, action_repeat):
        self.envs = [_load(domain, task, s) for s in seeds]
        self.repeat = int(action_repeat)
        layout = _obs_layout(self.envs[0])
        self._init_buffers(len(self.envs), int(sum(int(np.prod(s)) for _, s in layout)))
        self.action_dim = int(self.envs[0].action_spec().shape[0])
        self.spec = _spec_of(self.envs[0], domain, task)

    def _flatten(self, i, observation):
        parts = [np.ravel(v) for v in observation.values()]
        n = sum(p.size for p in parts)
        if n != self.obs_dim:
            raise ValueError(f"observation of env {i} has {n} values, spec says {self.obs_dim}")
        np.concatenate(parts, out=self.obs[i], casting="same_kind")

    def _first_observation(self, i):
        return self.envs[i].reset().observation

    def step(self, action_bytes):
        """Steps every env whose episode goes on `repeat` times (fewer at its end)."""
        actions = np.frombuffer(action_bytes, dtype=np.float32)
        actions = actions.reshape(len(self.envs), self.action_dim).astype(np.float64)
        for i, env in enumerate(self.envs):
            if self.ended[i]:
                self.reward[i] = self.terminated[i] = self.truncated[i] = 0.0
                continue
            a = actions[i]
            total = 0.0
            for _ in range(self.repeat):
                ts = env.step(a)
                total += ts.reward or 0.0
                if ts.last():
                    break
            self._flatten(i, ts.observation)
            self.reward[i] = total
            if ts.last():
                self.ended[i] = True
                term = ts.discount == 0.0
                self.terminated[i] = 1.0 if term else 0.0
                self.truncated[i] = 0.0 if term else 1.0
            else:
                self.terminated[i] = 0.0
                self.truncated[i] = 0.0
        return self.out

    def rng_state(self):
        """JSON of each env's task generator (what its next reset draws from)."""
        states = []
        for env in self.envs:
            name, keys, pos, has_gauss, cached = env.task.random.get_state()
            states.append(
                {
                    "name": name,
                    "keys": [int(k) for k in keys],
                    "pos": int(pos),
                    "has_gauss": int(has_gauss),
                    "cached_gaussian": float(cached),
                }
            )
        return json.dumps(states)

    def set_rng_state(self, text):
        """Restores what rng_state() returned (between episodes)."""
        states = json.loads(text)
        if len(states) != len(self.envs):
            raise ValueError(
                f"generator state of {len(states)} environments given to {len(self.envs)}"
            )
        for env, s in zip(self.envs, states):
            keys = np.array(s["keys"], dtype=np.uint32)
            env.task.random.set_state(
                (s["name"], keys, s["pos"], s["has_gauss"], s["cached_gaussian"])
            )
        self.ended = [True] * len(self.envs)
        return ""

    def render(self, i, height, width, camera_id):
        """(height, width, RGB bytes) of env i's current state."""
        frame = self.envs[i].physics.render(height=height, width=width, camera_id=camera_id)
        return int(height), int(width), np.ascontiguousarray(frame, dtype=np.uint8).tobytes()
