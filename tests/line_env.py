"""A deterministic task for the resume tests: `--env tests.line_env:Line-v0`.

Importing this module registers Line-v0 (gymnasium's `module:EnvId` syntax imports it first). Every
episode starts at the same state and lasts exactly EPISODE_STEPS steps (a time limit, never a
termination), and neither reset nor step draws a random number: a run stopped at a checkpoint on an
episode boundary and resumed (which starts a new episode) is then, step for step, the run that never
stopped, and a resumed script must give its eval.csv and model.pt bit for bit.

Unbounded-v0 and Image-v0 are tasks make_env must refuse (an unbounded action box, a 2-D observation).
"""

import gymnasium as gym
import numpy as np

EPISODE_STEPS = 25


class LineEnv(gym.Env):
    """A point on a line pushed by the action from x = 0.5; reward -(x^2 + 0.01 a^2)."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)  # not [-1, 1]: exercises the rescaling
        self.x, self.t = 0.5, 0

    def _obs(self):
        return np.array([self.x, self.t / EPISODE_STEPS], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = 0.5, 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -2.0, 2.0))
        self.x = float(np.clip(self.x + 0.1 * a, -10.0, 10.0))
        return self._obs(), -(self.x ** 2 + 0.01 * a ** 2), False, False, {}


class UnboundedEnv(LineEnv):
    def __init__(self):
        super().__init__()
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)


class ImageEnv(LineEnv):
    def __init__(self):
        super().__init__()
        self.observation_space = gym.spaces.Box(0.0, 1.0, (4, 4), np.float32)


for _id, _cls in [("Line-v0", "LineEnv"), ("Unbounded-v0", "UnboundedEnv"), ("Image-v0", "ImageEnv")]:
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=f"tests.line_env:{_cls}", max_episode_steps=EPISODE_STEPS)
