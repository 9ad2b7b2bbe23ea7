"""Tiny environments that turn NaN: `--env tests.nan_env:NanReward-v0` (or NanObservation-v0).

Importing this module registers both (gymnasium's `module:EnvId` syntax imports it first).
NanReward-v0: each instance gives finite rewards for its first NAN_AFTER steps (counted over all its
episodes) and NaN afterwards, so a training run must stop with a non-finite loss soon after that step.
NanObservation-v0: the observation of an instance's NAN_OBSERVATION_AT-th step is NaN (only that
one), so the action after it is NaN while every loss is still finite; it asserts on a non-finite
action, as pybullet's tasks do.
"""

import gymnasium as gym
import numpy as np

NAN_AFTER = 120
NAN_OBSERVATION_AT = 60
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


class NanObservationEnv(NanRewardEnv):
    """NanRewardEnv's point, whose observation at step NAN_OBSERVATION_AT is NaN."""

    def step(self, action):
        assert np.isfinite(action).all(), "the environment was given a non-finite action"
        obs, reward, terminated, truncated, info = super().step(action)
        if self.total_steps == NAN_OBSERVATION_AT:
            obs = np.full_like(obs, np.nan)
        return obs, reward, terminated, truncated, info


for name in ("NanReward", "NanObservation"):
    if f"{name}-v0" not in gym.registry:
        gym.register(id=f"{name}-v0", entry_point=f"tests.nan_env:{name}Env", max_episode_steps=EPISODE_STEPS)
