"""Stochastic tasks: wrappers that add noise to any gymnasium task, each with its own seeded stream.

The four flags of every script (all off by default), in one table that the run folders' names,
algos/evaluate.py, bench/sweep/sweep.py and bench/plots/plot.py all read:

    --reward-noise SIGMA     r + N(0, SIGMA^2)
    --action-noise SIGMA     N(0, SIGMA^2) on the executed action in the normalised box [-1, 1], clipped
    --sticky-actions P       with probability P the previous action is executed again (Machado et al. 2018)
    --obs-noise SIGMA        N(0, SIGMA^2) on every observation the agent sees

The wrappers act on the training and the evaluation environment alike, and each reseeds its stream
at every seeded reset (from --seed, as the environments): a run stays reproducible.
"""

import gymnasium as gym
import numpy as np

# flag (an Args field) -> its short name in a run's setting label (utils.naming.setting_label)
NOISE_FLAGS = {"reward_noise": "rnoise", "action_noise": "anoise", "sticky_actions": "sticky", "obs_noise": "onoise"}


class SeededNoise(gym.Wrapper):
    """A wrapper with its own random stream, reseeded from the seed of every seeded reset (the stream
    number keeps the four wrappers' draws apart): the same seed gives the same noise."""

    STREAM = 0

    def __init__(self, env, scale: float):
        super().__init__(env)
        self.scale = scale
        self.rng = np.random.default_rng([0, self.STREAM])

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng([seed, self.STREAM])
        return self.env.reset(seed=seed, options=options)


class RewardNoise(SeededNoise):
    """--reward-noise SIGMA: r + N(0, SIGMA^2); transitions unchanged, the return's variance grows."""

    STREAM = 1

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, float(reward) + self.scale * self.rng.standard_normal(), terminated, truncated, info


class ActionNoise(SeededNoise):
    """--action-noise SIGMA: the executed action is a + N(0, SIGMA^2) in the normalised box [-1, 1],
    clipped to it, then mapped to the environment's box."""

    STREAM = 2

    def step(self, action):
        low, high = self.env.action_space.low, self.env.action_space.high
        unit = 2 * (np.asarray(action, dtype=np.float64) - low) / (high - low) - 1
        unit = np.clip(unit + self.scale * self.rng.standard_normal(unit.shape), -1.0, 1.0)
        return self.env.step((low + (unit + 1) / 2 * (high - low)).astype(self.env.action_space.dtype))


class StickyActions(SeededNoise):
    """--sticky-actions P: with probability P the previous step's action is executed again instead of a
    (never at an episode's first step), as Machado et al. 2018's sticky actions for the ALE."""

    STREAM = 3

    def reset(self, *, seed=None, options=None):
        self.previous = None
        return super().reset(seed=seed, options=options)

    def step(self, action):
        if self.previous is not None and self.rng.random() < self.scale:
            action = self.previous
        self.previous = np.array(action, copy=True)
        return self.env.step(action)


class ObservationNoise(SeededNoise):
    """--obs-noise SIGMA: the agent sees s + N(0, SIGMA^2) (after reset and every step); the task's
    state is unchanged."""

    STREAM = 4

    def noisy(self, obs):
        return (obs + self.scale * self.rng.standard_normal(obs.shape)).astype(obs.dtype)

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        return self.noisy(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.noisy(obs), reward, terminated, truncated, info


def make_stochastic(env: gym.Env, reward_noise=0.0, action_noise=0.0, sticky_actions=0.0, obs_noise=0.0) -> gym.Env:
    """The task with the noises that are not 0: sticky actions decide which action is executed,
    action noise then perturbs it (StickyActions outside ActionNoise); reward and observation noise
    act on what comes back."""
    if action_noise > 0:
        env = ActionNoise(env, action_noise)
    if sticky_actions > 0:
        env = StickyActions(env, sticky_actions)
    if reward_noise > 0:
        env = RewardNoise(env, reward_noise)
    if obs_noise > 0:
        env = ObservationNoise(env, obs_noise)
    return env


def reseed_noise(env: gym.Env, seed):
    """Give the environment's own generator and every stochastic-task wrapper of env a stream of its
    own from `seed` (a list of ints), after the reset that drew s0: rollouts from one reset seed (one
    s0) then draw independent transitions, rewards and noise (the calibration's rollouts)."""
    env.unwrapped.np_random = np.random.default_rng([*seed, 99])
    while isinstance(env, gym.Wrapper):
        if isinstance(env, SeededNoise):
            env.rng = np.random.default_rng([*seed, env.STREAM])
        env = env.env
