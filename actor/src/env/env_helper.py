"""The Python half of iqrl's Gymnasium and custom environments (run inside the actor's
embedded interpreter; see actor/src/env.rs). dm_control has its own (dmc_helper.py).

The same batch interface as dmc_helper.Batch: one call per batch step steps K
environments with action repeat and flattens their observations into one contiguous
float32 buffer. An environment whose episode has ended is parked (not stepped, reward
0, both flags 0) until reset() or reset_some() starts it again.

Environments:
- `gym`: gymnasium.make(id, render_mode="rgb_array") (the renderer is made only when a
  frame is asked for). Seeded as a Gymnasium user does: reset(seed=s) the first time,
  reset() after that.
- `py`: the user's factory, "module:function" or "path/file.py:function", called with
  `seed=` and/or `render_mode="rgb_array"` where it takes parameters of those names.
  It returns a Gymnasium-style environment (reset() -> (obs, info), step(a) -> (obs,
  reward, terminated, truncated, info), action_space, observation_space; seeded like
  `gym`) or a dm_env-style one (reset()/step(a) -> TimeStep, action_spec(),
  observation_spec(); the episode ends at TimeStep.last(), terminated when its discount
  is 0, else truncated).

Observations: a flat array, or a dict of arrays, flattened as gymnasium.spaces.flatten
does: the keys in the observation space's order (a gymnasium Dict space sorts plain-dict
keys; dm_env: the observation_spec's order), nested dicts depth first, each value raveled
in C order, then float64 -> float32 by numpy rounding. Refused, with the reason:
discrete or non-vector actions, unbounded actions, image observations (uint8 arrays of
2 or more axes, or any of 3 or more), spaces other than Box and Dict.
"""

import importlib
import importlib.util
import inspect
import json
import math
import os
import sys

import numpy as np
from iqrl_batch_buffers import LockstepBuffers


class EnvSpecError(ValueError):
    """What an environment has that iqrl cannot train on, or a factory that is missing."""


# Factories loaded so far, by reference (a file module is executed once per process).
_FACTORIES = {}


def _load_factory(ref):
    if ref in _FACTORIES:
        return _FACTORIES[ref]
    where, _, name = ref.rpartition(":")
    if where.endswith(".py") or "/" in where:
        path = os.path.abspath(where)
        if not os.path.isfile(path):
            raise EnvSpecError(f"no file {path} (py:{ref}: the factory's file)")
        modname = "iqrl_custom_env_%d" % len(_FACTORIES)
        spec = importlib.util.spec_from_file_location(modname, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[modname] = module
        spec.loader.exec_module(module)
    else:
        if os.getcwd() not in sys.path:
            sys.path.append(os.getcwd())
        try:
            module = importlib.import_module(where)
        except ModuleNotFoundError as e:
            if e.name and (where == e.name or where.startswith(e.name + ".")):
                raise EnvSpecError(
                    f"cannot import module `{where}` ({e}); it must be importable from the "
                    f"Python environment {sys.prefix}, the current directory {os.getcwd()} "
                    "or PYTHONPATH, or name a file: py:/path/to/file.py:FUNCTION"
                ) from None
            raise
    factory = getattr(module, name, None)
    if factory is None or not callable(factory):
        public = sorted(n for n, v in vars(module).items() if callable(v) and not n.startswith("_"))
        raise EnvSpecError(
            f"`{where}` has no function `{name}` (py:{ref}); callables there: {', '.join(public) or 'none'}"
        )
    _FACTORIES[ref] = factory
    return factory


def _call_factory(factory, seed):
    try:
        params = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        params = {}
    kwargs = {}
    if "seed" in params:
        kwargs["seed"] = int(seed)
    if "render_mode" in params:
        kwargs["render_mode"] = "rgb_array"
    return factory(**kwargs)


def _space_layout(space, what, path=()):
    """[(key path, shape)] of a Box or (nested) Dict space, in flattening order."""
    kind = type(space).__name__
    if kind == "Dict" and hasattr(space, "spaces"):
        out = []
        for k, sub in space.spaces.items():
            out.extend(_space_layout(sub, what, path + (k,)))
        return out
    if kind == "Box":
        return [(path, _check_array(space.shape, space.dtype, what, path))]
    raise EnvSpecError(
        f"{what}: observation {'/'.join(map(str, path)) or 'space'} is {space}; iqrl takes "
        "a Box (array) observation or a Dict of them"
    )


def _check_array(shape, dtype, what, path):
    shape = tuple(int(d) for d in shape)
    dtype = np.dtype(dtype)
    key = "/".join(map(str, path)) or "observation"
    if (dtype == np.uint8 and len(shape) >= 2) or len(shape) >= 3:
        raise EnvSpecError(
            f"{what}: `{key}` looks like an image ({dtype} {shape}); image observations are "
            "not supported: iqrl learns from state vectors (flat or dict-of-arrays float "
            "observations)"
        )
    if dtype.kind not in "fiub":
        raise EnvSpecError(f"{what}: `{key}` has dtype {dtype}, not a number")
    return shape


def _bounds(low, high, shape, what):
    if len(shape) != 1 or shape[0] < 1:
        raise EnvSpecError(
            f"{what}: the action space has shape {tuple(shape)}; iqrl needs a vector of actions"
        )
    low = np.broadcast_to(np.asarray(low, dtype=np.float64), shape).astype(np.float32)
    high = np.broadcast_to(np.asarray(high, dtype=np.float64), shape).astype(np.float32)
    for j in range(shape[0]):
        if not (math.isfinite(low[j]) and math.isfinite(high[j]) and low[j] < high[j]):
            raise EnvSpecError(
                f"{what}: action dimension {j} has bounds [{low[j]}, {high[j]}]; iqrl's policy "
                "is scaled to the bounds, so every action dimension needs finite bounds with "
                "low < high (e.g. gymnasium.wrappers.RescaleAction or a clipped Box)"
            )
    return [float(x) for x in low], [float(x) for x in high]


def _discrete(what, space):
    return EnvSpecError(
        f"{what}: discrete actions ({space}) are not supported: iqrl's policy (TD3) acts in "
        "a bounded continuous Box"
    )


def _flatten(value, layout):
    if len(layout) == 1 and layout[0][0] == ():
        return [np.asarray(value, dtype=np.float64).ravel()]
    parts = []
    for path, _ in layout:
        v = value
        for k in path:
            v = v[k]
        parts.append(np.asarray(v, dtype=np.float64).ravel())
    return parts


def _time_limit(env):
    """The registered max_episode_steps, else that of a TimeLimit wrapper, else none."""
    steps = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    e = env
    while not steps and e is not None:
        steps = getattr(e, "_max_episode_steps", None)
        e = getattr(e, "env", None)
    return float(steps) if steps else math.inf


class _GymStyle:
    """A Gymnasium-style environment: reset(seed=) once, then reset()."""

    def __init__(self, env, seed, what):
        self.env, self.seed, self.what = env, seed, what
        a = env.action_space
        if type(a).__name__ in ("Discrete", "MultiDiscrete", "MultiBinary") or not hasattr(a, "low"):
            raise _discrete(what, a)
        if np.dtype(a.dtype).kind not in "f":
            raise _discrete(what, a)
        self.low, self.high = _bounds(a.low, a.high, a.shape, what)
        self.layout = _space_layout(env.observation_space, what)
        self.step_limit = _time_limit(env)
        self.renderers = {}

    def reset(self):
        if self.seed is not None:
            obs, _ = self.env.reset(seed=int(self.seed))
            self.seed = None
        else:
            obs, _ = self.env.reset()
        return obs

    def step(self, a):
        obs, r, terminated, truncated, _ = self.env.step(a.astype(np.float32))
        return obs, float(r), bool(terminated), bool(truncated)

    def _generator(self):
        u = getattr(self.env, "unwrapped", self.env)
        rng = getattr(u, "np_random", None)
        return rng if hasattr(rng, "bit_generator") else None

    def rng_state(self):
        rng = self._generator()
        return None if rng is None else rng.bit_generator.state

    def set_rng_state(self, s):
        rng = self._generator()
        if s is not None and rng is not None:
            rng.bit_generator.state = s
        self.seed = None

    def render(self, height, width, camera_id):
        u = self.env.unwrapped
        if hasattr(u, "mujoco_renderer") and hasattr(u, "model"):
            key = (height, width, camera_id)
            if key not in self.renderers:
                from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

                g = u.model.vis.global_
                g.offwidth, g.offheight = max(g.offwidth, width), max(g.offheight, height)
                cam = None if camera_id == 0 else camera_id
                self.renderers[key] = MujocoRenderer(
                    u.model, u.data, u.mujoco_renderer.default_cam_config, width, height,
                    camera_id=cam,
                )
            return self.renderers[key].render("rgb_array")
        return self.env.render()


class _DmEnvStyle:
    """A dm_env-style environment (TimeStep API, specs)."""

    def __init__(self, env, what):
        self.env, self.what = env, what
        a = env.action_spec()
        if hasattr(a, "num_values") or np.dtype(a.dtype).kind in "iub":
            raise _discrete(what, a)
        if not (hasattr(a, "minimum") and hasattr(a, "maximum")):
            raise EnvSpecError(
                f"{what}: the action spec {a} has no bounds; iqrl needs a BoundedArray with "
                "finite minimum and maximum"
            )
        self.low, self.high = _bounds(a.minimum, a.maximum, a.shape, what)
        o = env.observation_spec()
        items = list(o.items()) if hasattr(o, "items") else [((), o)]
        self.layout = [
            ((k,) if k != () else (), _check_array(v.shape, v.dtype, what, (k,) if k != () else ()))
            for k, v in items
        ]
        self.step_limit = float(getattr(env, "_step_limit", math.inf))

    def reset(self):
        return self.env.reset().observation

    def step(self, a):
        ts = self.env.step(a.astype(np.float64))
        last = ts.last()
        terminated = bool(last and ts.discount == 0.0)
        return ts.observation, float(ts.reward or 0.0), terminated, bool(last and not terminated)

    def rng_state(self):
        rs = getattr(getattr(self.env, "task", None), "random", None)
        if not isinstance(rs, np.random.RandomState):
            return None
        name, keys, pos, has_gauss, cached = rs.get_state()
        return [name, [int(k) for k in keys], int(pos), int(has_gauss), float(cached)]

    def set_rng_state(self, s):
        if s is not None:
            name, keys, pos, has_gauss, cached = s
            self.env.task.random.set_state((name, np.array(keys, dtype=np.uint32), pos, has_gauss, cached))

    def render(self, height, width, camera_id):
        physics = getattr(self.env, "physics", None)
        if physics is None:
            raise EnvSpecError(f"{self.what}: this dm_env-style environment has no physics to render")
        return physics.render(height=height, width=width, camera_id=camera_id)


def _mujoco_warning(message):
    # MuJoCo would append its warnings to MUJOCO_LOG.TXT in the working directory;
    # the model compiler's deprecation notice (HalfCheetah, Ant: settotalmass) is noise.
    if "deprecated" not in message:
        print(f"MuJoCo warning: {message}", file=sys.stderr)


def _quiet_mujoco():
    try:
        import mujoco
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_mujoco_warning)


def _open(kind, name, seed):
    """One environment of task `name` (a gym id or a factory reference), wrapped."""
    what = f"{kind}:{name}"
    _quiet_mujoco()
    if kind == "gym":
        import gymnasium

        return _GymStyle(gymnasium.make(name, render_mode="rgb_array"), seed, what)
    env = _call_factory(_load_factory(name), seed)
    if hasattr(env, "action_space") and hasattr(env, "observation_space"):
        return _GymStyle(env, seed, what)
    if callable(getattr(env, "action_spec", None)) and callable(getattr(env, "observation_spec", None)):
        return _DmEnvStyle(env, what)
    raise EnvSpecError(
        f"{what} returned a {type(env).__name__}, neither a Gymnasium-style environment "
        "(reset, step, action_space, observation_space) nor a dm_env-style one (reset, step, "
        "action_spec, observation_spec)"
    )


def _spec_of(env):
    shapes = [list(s) for _, s in env.layout]
    return {
        "obs_keys": ["/".join(map(str, p)) or "observation" for p, _ in env.layout],
        "obs_shapes": shapes,
        "obs_dim": int(sum(int(np.prod(s)) for s in shapes)),
        "action_dim": len(env.low),
        "action_low": env.low,
        "action_high": env.high,
        "step_limit": env.step_limit,
    }


def spec(kind, name):
    """Sizes and bounds of one task, read from one environment of it (seed 0)."""
    env = _open(kind, name, 0)
    try:
        return _spec_of(env)
    finally:
        close = getattr(env.env, "close", None)
        if callable(close):
            close()


class Batch(LockstepBuffers):
    """K environments of one task, stepped in lockstep."""

    def __init__(self, kind, name, seeds, action_repeat):
        self.envs = [_open(kind, name, s) for s in seeds]
        self.repeat = int(action_repeat)
        self.spec = _spec_of(self.envs[0])
        self._init_buffers(len(self.envs), self.spec["obs_dim"])
        self.action_dim = self.spec["action_dim"]
        self.layout = self.envs[0].layout

    def _flatten(self, i, observation):
        parts = _flatten(observation, self.layout)
        n = sum(p.size for p in parts)
        if n != self.obs_dim:
            raise ValueError(f"observation of env {i} has {n} values, its space says {self.obs_dim}")
        self.obs[i] = np.concatenate(parts)

    def _first_observation(self, i):
        return self.envs[i].reset()

    def step(self, action_bytes):
        """Steps every env whose episode goes on `repeat` times (fewer at its end)."""
        actions = np.frombuffer(action_bytes, dtype=np.float32)
        actions = actions.reshape(len(self.envs), self.action_dim)
        for i, env in enumerate(self.envs):
            self.terminated[i] = self.truncated[i] = 0.0
            if self.ended[i]:
                self.reward[i] = 0.0
                continue
            total = 0.0
            for _ in range(self.repeat):
                obs, r, terminated, truncated = env.step(actions[i])
                total += r
                if terminated or truncated:
                    break
            self._flatten(i, obs)
            self.reward[i] = total
            self.terminated[i] = 1.0 if terminated else 0.0
            self.truncated[i] = 1.0 if truncated else 0.0
            self.ended[i] = terminated or truncated
        return self.out

    def rng_state(self):
        """JSON of each env's generator (what its next reset draws from; null: unknown)."""
        return json.dumps([env.rng_state() for env in self.envs])

    def set_rng_state(self, text):
        """Restores what rng_state() returned (between episodes)."""
        states = json.loads(text)
        if len(states) != len(self.envs):
            raise ValueError(f"generator state of {len(states)} environments given to {len(self.envs)}")
        for env, s in zip(self.envs, states):
            env.set_rng_state(s)
        self.ended = [True] * len(self.envs)
        return ""

    def render(self, i, height, width, camera_id):
        """(height, width, RGB bytes) of env i's current state."""
        frame = self.envs[i].render(height, width, camera_id)
        if frame is None:
            raise EnvSpecError(
                f"{self.envs[i].what} rendered nothing: its factory must take render_mode "
                "and create the environment with render_mode='rgb_array'"
            )
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3:
            raise EnvSpecError(f"{self.envs[i].what} rendered an array of shape {frame.shape}, not H x W x 3")
        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        return int(frame.shape[0]), int(frame.shape[1]), frame.tobytes()
