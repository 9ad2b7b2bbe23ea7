"""The paper's other two tasks, AntBulletEnv-v0 and HumanoidBulletEnv-v0, run by every script.

A few hundred steps each (random steps, updates, an evaluation, the saved model), so that a task
whose shapes, action bounds or termination the scripts get wrong cannot pass unseen. Hopper and
Pendulum have the full end-to-end checks of tests/test_end_to_end.py.
"""

import csv

import gymnasium as gym
import numpy as np
import pytest
import torch

from tests.conftest import tiny_for, train_in_process
from utils.envs import to_env_action

# (observation size, action size) of the pybullet_envs_gymnasium tasks, both with actions in [-1, 1]
TASKS = {"AntBulletEnv-v0": (28, 8), "HumanoidBulletEnv-v0": (44, 17)}


@pytest.fixture(scope="module")
def bullet_runs(tmp_path_factory):
    """bullet_runs(module, env_id) -> run folder of a 300-step in-process train() (made once)."""
    cache = {}

    def get(module, env_id):
        key = (module.__name__, env_id)
        if key not in cache:
            out = tmp_path_factory.mktemp(f"{module.__name__}_{env_id}")
            train_in_process(module, dict(tiny_for(module.__name__.removeprefix("algos_")), env=env_id,
                                          total_timesteps=300, learning_starts=100, eval_freq=300,
                                          output_dir=str(out), run_name="run"))
            cache[key] = out / "run"
        return cache[key]

    return get


@pytest.mark.parametrize("env_id", list(TASKS))
def test_task_runs_with_its_shapes(algo, env_id, bullet_runs, read_scalars):
    run_dir = bullet_runs(algo, env_id)
    obs_dim, act_dim = TASKS[env_id]
    model = torch.load(run_dir / "model.pt", map_location="cpu", weights_only=True)
    assert (model["obs_dim"], model["act_dim"]) == (obs_dim, act_dim)
    assert model["action_low"] == [-1.0] * act_dim and model["action_high"] == [1.0] * act_dim
    with open(run_dir / "eval.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [300] and np.isfinite(float(rows[0]["mean_return"]))
    scalars = read_scalars(run_dir)
    assert all(np.isfinite(v) for _, v in scalars["losses/critic_loss"])
    lengths = [v for _, v in scalars.get("charts/episodic_length", [])]
    if env_id == "HumanoidBulletEnv-v0":
        # a random humanoid falls within a few dozen steps: episodes end by termination, long before
        # the 1000-step time limit, and a new one starts each time
        assert len(lengths) >= 3 and max(lengths) < 200, lengths
        assert sum(lengths) <= 300
    else:
        # an ant does not fall over under random actions: no episode ends in 300 steps
        assert lengths == [], lengths


@pytest.mark.parametrize("env_id", list(TASKS))
def test_actions_reach_the_bounds(algo, env_id):
    """The normalised actions -1 and 1 are the task's bounds (utils.envs); the script's actor keeps inside them."""
    import pybullet_envs_gymnasium  # noqa: F401

    env = gym.make(env_id)
    space = env.action_space
    env.close()
    act_dim = TASKS[env_id][1]
    np.testing.assert_array_equal(to_env_action(-np.ones(act_dim, np.float32), space), space.low)
    np.testing.assert_array_equal(to_env_action(np.ones(act_dim, np.float32), space), space.high)
    actor = algo.Actor(TASKS[env_id][0], act_dim, 16)
    with torch.no_grad():
        action = actor.act(100 * torch.randn(64, TASKS[env_id][0]))
    assert action.shape == (64, act_dim) and bool((action.abs() <= 1).all())
