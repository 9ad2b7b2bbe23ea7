"""A one-step choice between a safe and a risky way: `--env tasks.risky:RiskyChoice-v0`.

Importing this module registers RiskyChoice-v0 (gymnasium's `module:EnvId` syntax imports it first;
algos/, which holds this `tasks` package, is on sys.path when a script runs).

    python algos/sac_qr.py --env tasks.risky:RiskyChoice-v0 --risk cvar --risk-param 0.25 \
        --total-timesteps 3000 --learning-starts 500 --eval-freq 500 --n-quantiles 7

Each episode is one step. The observation is the constant [1.0]; the action a in [-1, 1] says how
much of the way goes along the risky path, x = (a + 1) / 2 in [0, 1] (x = 0 the safe way, x = 1 the
risky one), and the reward, the whole return, is

    R = 1 + x * Y,   Y = +1 with probability 1 - P_LOSS = 0.9,   Y = -LOSS = -4 with probability 0.1

The return distribution of x in closed form: R = 1 + x with probability 0.9 and 1 - 4x with
probability 0.1 (a point mass 1 at x = 0): mean 1 + 0.5 x, lower 10 % tail 1 - 4x. Its quantile
function is F^-1_x(tau) = 1 - 4x for tau < 0.1 and 1 + x for tau >= 0.1, so every distorted value
is linear in x:

    Q_beta(x) = E[F^-1_x(beta(U))] = 1 + x * (1 - 5 * G(0.1)),   G = beta^-1,  G(0.1) = P(beta(U) < 0.1)

and the best x is 1 (risky) when G(0.1) < 0.2 and 0 (safe) when G(0.1) > 0.2; a critic that learns
the distribution well gets the same answer from its own staircase. With the scripts' distortions:

    setting          G(0.1)   slope 1 - 5 G(0.1)   best way
    neutral           0.100       +0.500            risky (mean 1.5 against 1)
    cvar 0.25         0.400       -1.000            safe  (CVaR_0.25 of the risky way: 0)
    wang -0.75        0.298       -0.488            safe
    power -2          0.271       -0.355            safe
    wang +0.75        0.021       +0.895            risky
    power +2          0.001       +0.995            risky

(wang: G(u) = Phi(Phi^-1(u) - eta); power: G(u) = 1 - (1 - u)^(1 + |eta|) for eta < 0, u^(1 + eta) else.)
The slope is the whole task: a policy's final x, from its deterministic action, says which way it
took (bench/experiments/risk_choice.py reads it from model.pt).
"""

import gymnasium as gym
import numpy as np

P_LOSS = 0.1  # probability of the loss on the risky way
LOSS = 4.0  # Y = -LOSS then, +1 otherwise


def risky_share(action) -> float:
    """x = (a + 1) / 2 of an action a in [-1, 1] (clipped): 0 the safe way, 1 the risky one."""
    a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
    return (a + 1.0) / 2.0


class RiskyChoiceEnv(gym.Env):
    """One step: reward 1 + x * Y with x = (a + 1) / 2 and Y = +1 (p 0.9) or -4 (p 0.1); then terminated."""

    metadata = {"render_modes": []}

    def __init__(self):
        self.observation_space = gym.spaces.Box(0.0, 2.0, (1,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.ones(1, dtype=np.float32), {}

    def step(self, action):
        x = risky_share(action)
        y = -LOSS if self.np_random.random() < P_LOSS else 1.0
        return np.ones(1, dtype=np.float32), 1.0 + x * y, True, False, {"risky_share": x}


if "RiskyChoice-v0" not in gym.registry:
    gym.register(id="RiskyChoice-v0", entry_point="tasks.risky:RiskyChoiceEnv")
