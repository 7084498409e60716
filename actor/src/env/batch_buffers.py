"""What both batch helpers share (dmc_helper.Batch and env_helper.Batch): the one float32
buffer the Rust side reads per batch step, and resetting some or all of the K envs.

Loaded into the embedded interpreter as the module `iqrl_batch_buffers` before either
helper (see actor/src/env/python.rs). A subclass has `self.envs`, calls
`_init_buffers(k, obs_dim)`, and defines `_first_observation(i)` (env i's observation
after a reset) and `_flatten(i, observation)` (into row i of `self.obs`).
"""


class LockstepBuffers:
    """K envs' outputs in one buffer: K*obs_dim observations, then K rewards, K terminated
    flags, K truncated flags (float32, so the Rust side copies it in one go)."""

    def _init_buffers(self, k, obs_dim):
        # numpy is imported here, not at start-up, so that a venv without it (or without
        # dm_control) fails at the helper's own import, whose error names what is missing.
        import numpy as np

        self.obs_dim = obs_dim
        self.out = np.zeros(k * obs_dim + 3 * k, dtype=np.float32)
        self.obs = self.out[: k * obs_dim].reshape(k, obs_dim)
        tail = self.out[k * obs_dim :]
        self.reward, self.terminated, self.truncated = tail[:k], tail[k : 2 * k], tail[2 * k :]
        # An ended env is parked (not stepped, reward 0, both flags 0) until it is reset.
        self.ended = [True] * k

    def _reset(self, i):
        self._flatten(i, self._first_observation(i))
        self.ended[i] = False
        self.reward[i] = self.terminated[i] = self.truncated[i] = 0.0

    def reset(self):
        """Resets all K envs; returns the float32 buffer (only the obs part is meaningful)."""
        for i in range(len(self.envs)):
            self._reset(i)
        return self.out

    def reset_some(self, which):
        """Resets the envs `which`; the others keep their rows."""
        for i in which:
            self._reset(int(i))
        return self.out
