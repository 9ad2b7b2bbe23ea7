"""The calibration measure: the exact W1, the rollouts' returns, what a run writes, and a critic
trained on a task whose return distribution is known in closed form."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from tests.conftest import load_algo


# ---------------------------------------------------------------------------------------------
# The 1-Wasserstein distance, by hand
# ---------------------------------------------------------------------------------------------

HAND = [  # (atoms a, weights a, atoms b, weights b, W1 worked out by hand)
    ([0.0], [1.0], [3.0], [1.0], 3.0),  # two point masses: their distance
    ([0.0, 1.0], [0.5, 0.5], [0.5], [1.0], 0.5),  # half the mass 0.5 away each way
    ([0.0, 1.0], [0.25, 0.75], [0.0, 1.0], [0.5, 0.5], 0.25),  # a quarter of the mass moved by 1
    ([2.0, 0.0, 1.0], [1 / 3] * 3, [0.0, 1.0, 2.0], [1 / 3] * 3, 0.0),  # order does not matter
    ([0.0, 10.0], [0.9, 0.1], [0.0, 0.0, 0.0, 10.0, 10.0], [0.2] * 5, 3.0),  # 0.3 of the mass moved by 10
    ([1.0, 2.0, 3.0], [0.2, 0.3, 0.5], [0.0, 4.0], [0.5, 0.5], 0.2 * 1 + 0.3 * 2 + 0.5 * 1),  # 1.3
]


@pytest.mark.parametrize("case", range(len(HAND)))
def test_w1_by_hand(algo, case):
    a, wa, b, wb, expected = HAND[case]
    assert algo.wasserstein1(np.array(a), np.array(wa), np.array(b), np.array(wb)) == pytest.approx(expected, abs=1e-12)
    assert algo.wasserstein1(np.array(b), np.array(wb), np.array(a), np.array(wa)) == pytest.approx(expected, abs=1e-12)


def test_w1_of_a_shifted_critic_is_the_shift(algo):
    # an exact critic of RiskyChoice at x = 0.8 (atoms 1.8 with 0.9, -2.2 with 0.1), shifted by c
    atoms, weights = np.array([1.8, -2.2]), np.array([0.9, 0.1])
    assert algo.wasserstein1(atoms, weights, atoms, weights) == 0.0
    for c in [0.5, -2.0, 7.25]:
        assert algo.wasserstein1(atoms + c, weights, atoms, weights) == pytest.approx(abs(c), abs=1e-12)


def test_w1_against_a_sample_tends_to_zero(algo):
    # the N(0, 1) quantiles at N midpoints against 20000 draws: both close to N(0, 1), W1 small
    rng = np.random.default_rng(0)
    normal = torch.distributions.Normal(0.0, 1.0)
    quantiles = normal.icdf((torch.arange(200) + 0.5) / 200).numpy()
    sample = rng.standard_normal(20000)
    assert algo.wasserstein1(quantiles, np.full(200, 1 / 200), sample, np.full(20000, 1 / 20000)) < 0.03


# ---------------------------------------------------------------------------------------------
# The rollouts
# ---------------------------------------------------------------------------------------------


class Steps(gym.Env):
    """Reward 1 per step, a time limit of 5 steps (truncated), terminated at step `end` (or never)."""

    def __init__(self, end=None):
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.end, self.t = end, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(1, np.float32), 1.0, self.end is not None and self.t >= self.end, self.t >= 5, {}


def test_rollouts_go_through_the_time_limit_and_stop_at_a_termination(algo):
    gamma = 0.9
    horizon = algo.calibration_horizon(gamma)
    assert horizon == math.ceil(math.log(1e-3) / math.log(0.9)) == 66
    policy = lambda obs: (torch.zeros(1), 0.0)  # noqa: E731
    through = algo.calibration_rollouts(Steps(), np.zeros(1), policy, 3, 0, gamma, "cpu")
    np.testing.assert_allclose(through, (1 - gamma ** horizon) / (1 - gamma))  # 66 steps, not 5
    ended = algo.calibration_rollouts(Steps(end=3), np.zeros(1), policy, 2, 0, gamma, "cpu")
    np.testing.assert_allclose(ended, 1 + 0.9 + 0.81)
    # SAC's soft return: - alpha log pi of every later action (t >= 1), discounted
    soft = algo.calibration_rollouts(Steps(end=3), np.zeros(1), lambda obs: (torch.zeros(1), 0.5), 1, 0, gamma, "cpu")
    np.testing.assert_allclose(soft, 1 + 0.9 + 0.81 - 0.5 * (0.9 + 0.81))


def test_rollouts_of_a_stochastic_task_are_independent(algo):
    # RiskyChoice-v0's own randomness (the env's generator, reseeded with s0's seed at every rollout's
    # reset) must differ between the rollouts: the risky way loses with frequency 0.1
    env = gym.make("tasks.risky:RiskyChoice-v0")
    returns = algo.calibration_rollouts(env, np.array([1.0]), lambda obs: (torch.zeros(1), 0.0), 4000, 3, 0.99, "cpu")
    assert set(np.unique(returns)) == {2.0, -3.0}
    assert abs((returns < 0).mean() - 0.1) < 4 * math.sqrt(0.1 * 0.9 / len(returns))


def test_reseeded_noise_differs_per_rollout(algo):
    env = algo.make_env("Pendulum-v1", reward_noise=1.0)
    policy = lambda obs: (torch.zeros(1), 0.0)  # noqa: E731
    returns = algo.calibration_rollouts(env, np.zeros(1), policy, 4, 3, 0.5, "cpu")
    again = algo.calibration_rollouts(env, np.zeros(1), policy, 4, 3, 0.5, "cpu")
    assert len(set(returns.round(6))) == 4  # one s0, independent noise per rollout
    np.testing.assert_array_equal(returns, again)  # and the same for the same seed


# ---------------------------------------------------------------------------------------------
# What a run writes; the training stream is untouched
# ---------------------------------------------------------------------------------------------


def test_calibration_outputs_and_eval_csv_unchanged(algo, tiny_args, tmp_path, read_eval_csv, read_scalars):
    def run(name, episodes):
        args = algo.Args(**dict(tiny_args, env="Pendulum-v1", total_timesteps=120, eval_freq=60, output_dir=str(tmp_path),
                                run_name=name, calibration_episodes=episodes, gamma=0.9))
        algo.train(args)
        return tmp_path / name

    without, with_ = run("without", 0), run("with", 3)
    _, rows_without = read_eval_csv(without / "eval.csv")
    _, rows_with = read_eval_csv(with_ / "eval.csv")
    assert [row[:3] for row in rows_with] == [row[:3] for row in rows_without]
    assert not (without / "calibration.csv").exists()
    header, rows = read_eval_csv(with_ / "calibration.csv")
    assert header == ["step", "w1", "mean_error", "predicted_q", "return_mean", "return_std", "episodes"]
    assert [int(row[0]) for row in rows] == [60, 120] and all(row[-1] == "3" for row in rows)
    for row in rows:
        w1, mean_error, q, mean = map(float, row[1:5])
        assert w1 >= abs(mean_error) - 1e-3  # W1 bounds the difference of the means
        assert mean_error == pytest.approx(q - mean, abs=2e-3)
    assert (with_ / "calibration.png").stat().st_size > 1000
    scalars = read_scalars(with_)
    assert [s for s, _ in scalars["eval/calibration_w1"]] == [60, 120]
    assert "eval/calibration_mean_error" in scalars


def test_negative_calibration_episodes(algo, tiny_args):
    with pytest.raises(algo.UserError, match="calibration-episodes"):
        algo.check_args(algo.Args(**dict(tiny_args, calibration_episodes=-1)))


# ---------------------------------------------------------------------------------------------
# A trained critic on a task whose return distribution is known
# ---------------------------------------------------------------------------------------------


def test_trained_critic_knows_the_risky_tasks_distribution(risky_runs, read_eval_csv):
    """RiskyChoice-v0 at x has return 1 + x (p 0.9) or 1 - 4x (p 0.1), spread 5x: a briefly trained
    critic's W1 to its rollouts (200 one-step returns at the final evaluation) is a small part of it,
    and the critic's own staircase against the closed form is as close (conftest's risky_runs)."""
    algo = load_algo("sac_qr")
    run = risky_runs["neutral"]
    _, rows = read_eval_csv(run / "calibration.csv")
    w1, return_std = float(rows[-1][1]), float(rows[-1][5])
    model = torch.load(run / "model.pt", map_location="cpu", weights_only=True)
    actor = algo.Actor(1, 1, 32)
    actor.load_state_dict(model["actor"])
    critic = algo.QuantileCritics(1, 1, 32, 7, 2)
    critic.load_state_dict(model["critic"])
    with torch.no_grad():
        action = actor.act(torch.ones(1, 1))
        quantiles = critic(torch.ones(1, 1), action)[:, 0]  # (C, N)
    x = (action.item() + 1) / 2
    assert x > 0.5  # the neutral agent's risky way: a wide distribution to learn
    assert return_std > x  # the 200 rollouts hold both outcomes (a loss share of 0.1: std 0.3 * 5x = 1.5x)
    exact_atoms, exact_weights = np.array([1 + x, 1 - 4 * x]), np.array([0.9, 0.1])
    staircase = quantiles[quantiles.mean(-1).argmin()].numpy()
    to_closed_form = algo.wasserstein1(staircase, np.full(7, 1 / 7), exact_atoms, exact_weights)
    spread = 5 * x
    assert w1 < 0.2 * spread and to_closed_form < 0.2 * spread, (w1, to_closed_form, spread)
    # N = 7 fractions cannot place the 10 % step exactly: the best staircase is |1/7 - 0.1| * 5x away
    assert to_closed_form >= abs(1 / 7 - 0.1) * spread - 1e-3
