"""The environments of a run: gym.make with the checks a tanh policy needs, the stochastic tasks,
the map from the normalised action box to the task's, and the evaluation episodes."""

import os
from typing import Optional

import gymnasium as gym
import numpy as np
import torch

from tasks.stochastic import make_stochastic
from utils.checks import UserError


def make_env(env_id: str, render_mode: Optional[str] = None, **noise) -> gym.Env:
    """gym.make, with the Bullet ids registered when one is asked for; a user mistake becomes a UserError. render_mode goes
    to gym.make ("rgb_array": evaluate.py --video, --capture-video); noise, the NOISE_FLAGS' values,
    makes the task stochastic (make_stochastic)."""
    bullet_missing = False
    if "Bullet" in env_id:  # only the Bullet tasks need pybullet (a GPU node may lack it)
        try:
            import pybullet_envs_gymnasium  # noqa: F401  (registers HopperBulletEnv-v0 and friends)
        except ImportError:
            bullet_missing = True
    if render_mode == "rgb_array":  # pygame (classic control's renderer) would look for a display and
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # print 'error: XDG_RUNTIME_DIR ...' where there is none
    try:
        # only when asked: a custom env class need not take render_mode
        env = gym.make(env_id, **({"render_mode": render_mode} if render_mode else {}))
    except (gym.error.Error, ImportError, ValueError) as e:
        hint = " (pybullet_envs_gymnasium is not installed)" if bullet_missing and "Bullet" in env_id else ""
        raise UserError(f"unknown environment {env_id!r}{hint}: {e}") from None
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        env.close()
        raise UserError(f"environment {env_id!r} has a {type(space).__name__} action space; this script needs a Box")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        env.close()
        raise UserError(f"environment {env_id!r} has an unbounded action space; a tanh policy needs finite bounds")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        env.close()
        raise UserError(f"environment {env_id!r} needs a flat Box observation space, got {env.observation_space}")
    return gym.wrappers.RecordEpisodeStatistics(make_stochastic(env, **noise))


class NonFiniteAction(FloatingPointError):
    """An action with NaN or inf, stopped before the environment sees it: pybullet's tasks assert on
    it (a traceback), others go on from NaN states. The run names its cause (utils.run.Run)."""


def to_env_action(action: np.ndarray, space: gym.spaces.Box) -> np.ndarray:
    """Map a normalised action in [-1, 1]^A to the environment's box."""
    if not np.isfinite(action).all():
        raise NonFiniteAction("non-finite action")
    return space.low + (action + 1.0) * 0.5 * (space.high - space.low)


def check_renders(env: gym.Env, env_id: str):
    """--capture-video needs frames: a task that cannot render (classic control without pygame)
    stops the run now, with one line, not at its first evaluation."""
    try:
        env.reset()
        env.render()
    except gym.error.DependencyNotInstalled as e:
        env.close()
        raise UserError(f"--capture-video: {env_id} cannot render frames ({str(e).splitlines()[0]})") from None


def evaluate(actor, env, episodes, device):
    """Mean and std of the return of `episodes` deterministic episodes (actor.act)."""
    returns = []
    for _ in range(episodes):
        obs, _ = env.reset()
        done, total = False, 0.0
        while not done:
            with torch.no_grad():
                action = actor.act(torch.as_tensor(obs, dtype=torch.float32, device=device)).cpu().numpy()
            obs, reward, terminated, truncated, _ = env.step(to_env_action(action, env.action_space))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns)), float(np.std(returns))
