"""gymnasium's MuJoCo tasks (Hopper-v5, Humanoid-v5), run by every script (the expected-value baselines too): a 150-step in-process run
each (random steps, updates, an evaluation, model.pt), and the action map on Humanoid's box.

Humanoid-v5's actions lie in [-0.4, 0.4]^17, not [-1, 1]: a script that sent its normalised actions
unmapped would push every torque to the bound; the map is checked on the task itself.
"""

import csv
import importlib.util
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

from tests.conftest import ALGOS, TINY, load_algo, tiny_for, train_in_process
from utils.envs import make_env, to_env_action

pytestmark = pytest.mark.skipif(importlib.util.find_spec("mujoco") is None, reason="mujoco is not installed")
TASKS = {"Hopper-v5": (11, 3), "Humanoid-v5": (348, 17)}  # (observation size, action size)


@pytest.mark.parametrize("env_id", list(TASKS))
@pytest.mark.parametrize("name", [*ALGOS, "td3", "sac"])
def test_every_script_runs_a_mujoco_task(name, env_id, tmp_path):
    algo = load_algo(name)
    tiny = tiny_for(name) if name in ALGOS else {k: v for k, v in TINY.items() if k != "n_quantiles"}
    train_in_process(algo, dict(tiny, env=env_id, total_timesteps=150, learning_starts=60,
                                eval_freq=150, output_dir=str(tmp_path), run_name="run"))
    with open(tmp_path / "run" / "eval.csv", newline="") as f:
        rows = list(csv.reader(f))[1:]
    assert [int(r[0]) for r in rows] == [150] and np.isfinite(float(rows[0][1]))
    model = torch.load(tmp_path / "run" / "model.pt", weights_only=True)
    assert (model["obs_dim"], model["act_dim"]) == TASKS[env_id]
    low, high = np.array(model["action_low"]), np.array(model["action_high"])
    assert np.allclose(low, gym.make(env_id).action_space.low) and np.allclose(high, gym.make(env_id).action_space.high)


def test_humanoid_actions_are_mapped_to_its_box():
    env = make_env("Humanoid-v5")
    space = env.action_space
    assert np.allclose(space.low, -0.4) and np.allclose(space.high, 0.4)
    assert np.allclose(to_env_action(np.ones(17), space), 0.4)
    assert np.allclose(to_env_action(-np.ones(17), space), -0.4)
    assert np.allclose(to_env_action(np.zeros(17), space), 0.0)
    env.close()


def test_a_mujoco_task_needs_no_pybullet(monkeypatch):
    """The GPU node this project plans for has no pybullet: a MuJoCo id must not import it."""
    monkeypatch.delitem(sys.modules, "pybullet_envs_gymnasium", raising=False)  # as in a fresh process
    make_env("Hopper-v5").close()
    assert "pybullet_envs_gymnasium" not in sys.modules  # not imported (the Bullet ids alone need it)
