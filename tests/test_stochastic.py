"""The stochastic-task flags, once (algos/tasks/stochastic.py, through utils.envs.make_env): each
wrapper changes what it says and nothing else, is seeded, and reaches the run's name, config.json and
algos/evaluate.py."""

import json
import math

import gymnasium as gym
import numpy as np
import pytest

from tasks.stochastic import NOISE_FLAGS, make_stochastic
from tests.conftest import load_algo, tiny_for, train_in_process
from utils.checks import UserError
from utils.envs import make_env
from utils.run import RunArgs, check_run_args


def rollout(env, actions, seed):
    """(observations, rewards) of a fixed action sequence, resetting at every episode's end."""
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    for action in actions:
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            obs, _ = env.reset()
            observations.append(obs)
    return np.array(observations), np.array(rewards)


ACTIONS = [np.array([np.sin(0.05 * t)], dtype=np.float32) for t in range(2000)]  # 10 Pendulum episodes


def assert_normal_noise(diff, sigma):
    """diff ~ N(0, sigma^2): mean within 4 standard errors of 0, variance within 15 % of sigma^2."""
    n = diff.size
    assert abs(diff.mean()) < 4 * sigma / math.sqrt(n), diff.mean()
    assert abs(diff.var() / sigma ** 2 - 1) < 0.15, diff.var()


def test_no_flag_no_wrapper():
    env = gym.make("Pendulum-v1")
    assert make_stochastic(env) is env


def test_reward_noise_adds_variance_and_nothing_else():
    plain_obs, plain_rewards = rollout(make_env("Pendulum-v1"), ACTIONS, seed=5)
    noisy_obs, noisy_rewards = rollout(make_env("Pendulum-v1", reward_noise=2.0), ACTIONS, seed=5)
    np.testing.assert_array_equal(noisy_obs, plain_obs)  # the transitions are the same
    assert_normal_noise(noisy_rewards - plain_rewards, 2.0)


def test_obs_noise_perturbs_what_the_agent_sees_and_nothing_else():
    plain_obs, plain_rewards = rollout(make_env("Pendulum-v1"), ACTIONS, seed=5)
    noisy_obs, noisy_rewards = rollout(make_env("Pendulum-v1", obs_noise=0.3), ACTIONS, seed=5)
    np.testing.assert_array_equal(noisy_rewards, plain_rewards)  # the task's state is unchanged
    assert_normal_noise((noisy_obs - plain_obs).ravel(), 0.3)


class ActionRecorder(gym.Env):
    """Records the executed actions; a Box of [-2, 2], 50-step episodes."""

    def __init__(self):
        self.action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.executed, self.t = [], 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.executed.append(None)  # an episode's start
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        self.executed.append(float(np.asarray(action).reshape(-1)[0]))
        return np.zeros(1, np.float32), 0.0, False, self.t >= 50, {}


def test_action_noise_in_the_normalised_box():
    recorder = ActionRecorder()
    env = make_stochastic(recorder, action_noise=0.1)
    rollout(env, [np.array([0.4], np.float32)] * 5000 + [np.array([2.0], np.float32)] * 1000, seed=1)
    executed = np.array([a for a in recorder.executed if a is not None])
    middle, edge = executed[:5000], executed[5000:]
    # 0.4 of the box [-2, 2] is 0.2 in [-1, 1]; noise 0.1 there is 0.2 in the box (never clipped at 8 sigma)
    assert_normal_noise(middle - 0.4, 0.2)
    assert edge.max() <= 2.0 and (edge == 2.0).mean() == pytest.approx(0.5, abs=0.06)  # clipped half the time


def test_sticky_actions_repeat_with_frequency_p():
    recorder = ActionRecorder()
    env = make_stochastic(recorder, sticky_actions=0.25)
    agent = [np.array([(t % 997) / 1000], np.float32) for t in range(5000)]  # every step a new action
    rollout(env, agent, seed=1)
    episodes, current = [], []
    for a in recorder.executed:
        if a is None:
            current = []
            episodes.append(current)
        else:
            current.append(a)
    first_steps = [episode[0] for episode in episodes if episode]
    repeats = [later == earlier for episode in episodes for earlier, later in zip(episode, episode[1:])]
    p, n = np.mean(repeats), len(repeats)
    assert abs(p - 0.25) < 4 * math.sqrt(0.25 * 0.75 / n), p
    executed = [a for a in recorder.executed if a is not None]
    assert set(executed) <= {float(a[0]) for a in agent}  # only the agent's actions, some of them late
    assert len(first_steps) == 100


def test_same_seed_same_noise():
    flags = dict(reward_noise=1.0, obs_noise=0.1, action_noise=0.2, sticky_actions=0.3)
    a = rollout(make_env("Pendulum-v1", **flags), ACTIONS[:400], seed=11)
    b = rollout(make_env("Pendulum-v1", **flags), ACTIONS[:400], seed=11)
    c = rollout(make_env("Pendulum-v1", **flags), ACTIONS[:400], seed=12)
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[1], c[1])


BAD_NOISE = {
    "negative-reward-noise": (dict(reward_noise=-1.0), "--reward-noise"),
    "nan-obs-noise": (dict(obs_noise=float("nan")), "--obs-noise"),
    "sticky-one": (dict(sticky_actions=1.0), "[0, 1)"),
    "negative-action-noise": (dict(action_noise=-0.1), "--action-noise"),
}


@pytest.mark.parametrize("case", BAD_NOISE, ids=list(BAD_NOISE))
def test_bad_noise_flags(case):
    values, named = BAD_NOISE[case]
    with pytest.raises(UserError) as error:
        check_run_args(RunArgs(**values))
    assert named in str(error.value), str(error.value)


def test_every_noise_flag_is_a_run_flag_and_has_a_wrapper():
    """NOISE_FLAGS, the one table the run names and bench/ read, is RunArgs' four flags, each of which
    alone wraps the task in its own wrapper."""
    assert set(NOISE_FLAGS) <= set(RunArgs.__dataclass_fields__)
    assert all(getattr(RunArgs(), flag) == 0.0 for flag in NOISE_FLAGS)  # off by default
    wrappers = set()
    for flag in NOISE_FLAGS:
        env = make_stochastic(gym.make("Pendulum-v1"), **{flag: 0.1})
        wrappers.add(type(env).__name__)
    assert len(wrappers) == 4, wrappers


def test_noise_in_run_name_and_config_and_evaluate(tmp_path, run_evaluate):
    """A run of a noisy task names it, records it, and algos/evaluate.py evaluates on the same noisy task:
    its default episodes are the run's only (final) evaluation's, so the returns agree."""
    algo = load_algo("sac_qr")
    args = dict(tiny_for("sac_qr"), env="Pendulum-v1", total_timesteps=120, eval_freq=120, eval_episodes=2,
                output_dir=str(tmp_path), reward_noise=5.0, sticky_actions=0.25)
    result = train_in_process(algo, args)
    run_dir = result["run_dir"]
    assert "__s3__rnoise5__sticky0.25__" in run_dir, run_dir
    with open(f"{run_dir}/config.json") as f:
        config = json.load(f)
    assert config["reward_noise"] == 5.0 and config["sticky_actions"] == 0.25 and config["obs_noise"] == 0.0
    proc = run_evaluate(run_dir, "--episodes", "2")
    assert proc.returncode == 0, proc.stderr
    mean = float(proc.stdout.split("mean return over 2 episodes ")[1].split(" ")[0])
    assert mean == pytest.approx(result["final_mean_return"], abs=1e-3)
