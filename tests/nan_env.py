"""A tiny environment whose reward turns NaN: `--env tests.nan_env:NanReward-v0`.

Importing this module registers NanReward-v0 (gymnasium's `module:EnvId` syntax imports it first).
Each instance gives finite rewards for its first NAN_AFTER steps (counted over all its episodes)
and NaN afterwards, so a training run must stop with a non-finite loss soon after that step.
"""

import gymnasium as gym
import numpy as np

NAN_AFTER = 120
EPISODE_STEPS = 25


class NanRewardEnv(gym.Env):
    """A point on a line pushed by the action; reward -(x^2 + 0.01 a^2), NaN after NAN_AFTER steps."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-5.0, 5.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)  # not [-1, 1]: exercises the rescaling
        self.total_steps = 0
        self.x, self.t = 0.0, 0

    def _obs(self):
        return np.array([self.x, self.t / EPISODE_STEPS], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = float(self.np_random.uniform(-1.0, 1.0)), 0
        return self._obs(), {}

    def step(self, action):
        self.total_steps += 1
        self.t += 1
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -2.0, 2.0))
        self.x = float(np.clip(self.x + 0.1 * a, -5.0, 5.0))
        reward = -(self.x ** 2 + 0.01 * a ** 2) if self.total_steps <= NAN_AFTER else float("nan")
        return self._obs(), reward, False, False, {}


if "NanReward-v0" not in gym.registry:
    gym.register(id="NanReward-v0", entry_point="tests.nan_env:NanRewardEnv", max_episode_steps=EPISODE_STEPS)
