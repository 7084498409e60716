"""Small custom environments for the tests of `py:` tasks (actor/tests/env_gym.rs,
tests/env_cli.rs): each factory is named on the command line as
`py:tests/envs/tiny_env.py:FUNCTION` or, with this folder on PYTHONPATH,
`py:tiny_env:FUNCTION`.

- make_slider: a Gymnasium env that terminates (the cart leaves [-1, 1]) and is
  truncated (after 40 steps by a TimeLimit wrapper); dict observation whose insertion
  order (velocity, position) differs from its space's (sorted: position, velocity), and
  a random start drawn from the env's own np_random.
- make_dm_slider: the same dynamics in the dm_env style (TimeStep, specs).
- make_discrete, make_unbounded, make_image, make_nothing: what iqrl refuses.
"""

import dm_env
import gymnasium as gym
import numpy as np
from dm_env import specs
from gymnasium import spaces

LIMIT = 40
DT = 0.1


class Slider(gym.Env):
    """A cart on a rail pushed by the action in [-2, 2]; reward 1 - |x| a step."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, render_mode=None):
        inf = np.inf
        self.observation_space = spaces.Dict(
            {
                "velocity": spaces.Box(-inf, inf, (1,), np.float64),
                "position": spaces.Box(-inf, inf, (2,), np.float64),
            }
        )
        self.action_space = spaces.Box(-2.0, 2.0, (1,), np.float32)
        self.render_mode = render_mode
        self.x = self.v = 0.0

    def _obs(self):
        # Inserted velocity first: the flattening order is the space's, not this one.
        return {"velocity": np.array([self.v]), "position": np.array([self.x, self.x * self.x])}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-0.5, 0.5))
        self.v = 0.0
        return self._obs(), {}

    def step(self, action):
        self.v += DT * float(action[0])
        self.x += DT * self.v
        terminated = abs(self.x) > 1.0
        reward = 1.0 - min(abs(self.x), 1.0)
        return self._obs(), reward, terminated, False, {}

    def render(self):
        frame = np.zeros((24, 40, 3), np.uint8)
        col = int(np.clip((self.x + 1.0) / 2.0 * 39, 0, 39))
        frame[:, col] = (255, 128, 0)
        return frame


def make_slider(seed=None, render_mode=None):
    return gym.wrappers.TimeLimit(Slider(render_mode=render_mode), max_episode_steps=LIMIT)


class DmSlider(dm_env.Environment):
    """Slider as a dm_env environment; seeded through the factory."""

    def __init__(self, seed):
        self.random = np.random.RandomState(seed)
        self.t, self.x, self.v = 0, 0.0, 0.0

    def _obs(self):
        return {"position": np.array([self.x]), "velocity": np.array([self.v])}

    def reset(self):
        self.t, self.x, self.v = 0, float(self.random.uniform(-0.5, 0.5)), 0.0
        return dm_env.restart(self._obs())

    def step(self, action):
        self.t += 1
        self.v += DT * float(action[0])
        self.x += DT * self.v
        reward = 1.0 - min(abs(self.x), 1.0)
        if abs(self.x) > 1.0:
            return dm_env.termination(reward, self._obs())
        if self.t >= LIMIT:
            return dm_env.truncation(reward, self._obs())
        return dm_env.transition(reward, self._obs())

    def observation_spec(self):
        return {
            "position": specs.Array((1,), np.float64, "position"),
            "velocity": specs.Array((1,), np.float64, "velocity"),
        }

    def action_spec(self):
        return specs.BoundedArray((1,), np.float64, -2.0, 2.0, "push")


def make_dm_slider(seed):
    return DmSlider(seed)


class _Spaces(gym.Env):
    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def make_discrete():
    return _Spaces(spaces.Box(-1, 1, (3,)), spaces.Discrete(2))


def make_unbounded():
    return _Spaces(spaces.Box(-1, 1, (3,)), spaces.Box(-np.inf, np.inf, (2,), np.float32))


def make_image():
    box = spaces.Box(-1, 1, (3,))
    return _Spaces(spaces.Dict({"state": box, "pixels": spaces.Box(0, 255, (64, 64, 3), np.uint8)}), box)


def make_nothing():
    return 42
