"""The calibration measure (algos/utils/calibration.py, once): the exact W1, the rollouts' returns;
per script, its two hooks (the critic's distribution, the policy the target describes) and what a
run writes with them; and a critic trained on a task whose return distribution is known in closed form."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from tests.conftest import load_algo, train_in_process
from utils.calibration import calibration_horizon, calibration_rollouts, wasserstein1
from utils.envs import make_env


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
def test_w1_by_hand(case):
    a, wa, b, wb, expected = HAND[case]
    assert wasserstein1(np.array(a), np.array(wa), np.array(b), np.array(wb)) == pytest.approx(expected, abs=1e-12)
    assert wasserstein1(np.array(b), np.array(wb), np.array(a), np.array(wa)) == pytest.approx(expected, abs=1e-12)


def test_w1_of_a_shifted_critic_is_the_shift():
    # an exact critic of RiskyChoice at x = 0.8 (atoms 1.8 with 0.9, -2.2 with 0.1), shifted by c
    atoms, weights = np.array([1.8, -2.2]), np.array([0.9, 0.1])
    assert wasserstein1(atoms, weights, atoms, weights) == 0.0
    for c in [0.5, -2.0, 7.25]:
        assert wasserstein1(atoms + c, weights, atoms, weights) == pytest.approx(abs(c), abs=1e-12)


def test_w1_against_a_sample_tends_to_zero():
    # the N(0, 1) quantiles at N midpoints against 20000 draws: both close to N(0, 1), W1 small
    rng = np.random.default_rng(0)
    normal = torch.distributions.Normal(0.0, 1.0)
    quantiles = normal.icdf((torch.arange(200) + 0.5) / 200).numpy()
    sample = rng.standard_normal(20000)
    assert wasserstein1(quantiles, np.full(200, 1 / 200), sample, np.full(20000, 1 / 20000)) < 0.03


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


def test_rollouts_go_through_the_time_limit_and_stop_at_a_termination():
    gamma = 0.9
    horizon = calibration_horizon(gamma)
    assert horizon == math.ceil(math.log(1e-3) / math.log(0.9)) == 66
    policy = lambda obs: (torch.zeros(1), 0.0)  # noqa: E731
    through = calibration_rollouts(Steps(), np.zeros(1), policy, 3, 0, gamma, "cpu")
    np.testing.assert_allclose(through, (1 - gamma ** horizon) / (1 - gamma))  # 66 steps, not 5
    ended = calibration_rollouts(Steps(end=3), np.zeros(1), policy, 2, 0, gamma, "cpu")
    np.testing.assert_allclose(ended, 1 + 0.9 + 0.81)
    # SAC's soft return: - alpha log pi of every later action (t >= 1), discounted
    soft = calibration_rollouts(Steps(end=3), np.zeros(1), lambda obs: (torch.zeros(1), 0.5), 1, 0, gamma, "cpu")
    np.testing.assert_allclose(soft, 1 + 0.9 + 0.81 - 0.5 * (0.9 + 0.81))


def test_rollouts_of_a_stochastic_task_are_independent():
    # RiskyChoice-v0's own randomness (the env's generator, reseeded with s0's seed at every rollout's
    # reset) must differ between the rollouts: the risky way loses with frequency 0.1
    env = gym.make("tasks.risky:RiskyChoice-v0")
    returns = calibration_rollouts(env, np.array([1.0]), lambda obs: (torch.zeros(1), 0.0), 4000, 3, 0.99, "cpu")
    assert set(np.unique(returns)) == {2.0, -3.0}
    assert abs((returns < 0).mean() - 0.1) < 4 * math.sqrt(0.1 * 0.9 / len(returns))


def test_reseeded_noise_differs_per_rollout():
    env = make_env("Pendulum-v1", reward_noise=1.0)
    policy = lambda obs: (torch.zeros(1), 0.0)  # noqa: E731
    returns = calibration_rollouts(env, np.zeros(1), policy, 4, 3, 0.5, "cpu")
    again = calibration_rollouts(env, np.zeros(1), policy, 4, 3, 0.5, "cpu")
    assert len(set(returns.round(6))) == 4  # one s0, independent noise per rollout
    np.testing.assert_array_equal(returns, again)  # and the same for the same seed


# ---------------------------------------------------------------------------------------------
# What a run writes; the training stream is untouched
# ---------------------------------------------------------------------------------------------


def small_networks(algo, obs_dim=3, act_dim=2):
    """A small actor, critic and the critic hook's arguments (FQF: its FPN, with unequal fractions), seeded."""
    torch.manual_seed(0)
    actor = algo.Actor(obs_dim, act_dim, 16)
    if hasattr(algo, "QuantileCritics"):
        critic = algo.QuantileCritics(obs_dim, act_dim, 16, 5, 2)
        return actor, critic, (critic,)
    critic = algo.ImplicitQuantileCritics(obs_dim, act_dim, 16, 8, 8, 2)
    if not hasattr(algo, "FractionProposals"):
        return actor, critic, (critic,)
    fpn = algo.FractionProposals(embedding_dim=8, n_quantiles=5, n_critics=2)
    with torch.no_grad():
        fpn.logits.weight.normal_()  # away from the equal fractions it starts at
    return actor, critic, (critic, fpn)


def expected_distribution(algo, hook_args, obs, action):
    """What the script's critic says Z(s, a) is, from its own forward pass: (the atoms of both critics
    (C, n), their weights (C, n))."""
    name, critic = algo.__name__, hook_args[0]
    with torch.no_grad():
        if name.endswith("_qr"):
            quantiles = critic(obs[None], action[None])[:, 0]
            return quantiles, torch.full_like(quantiles, 1 / quantiles.shape[-1])
        if name.endswith("_iqn"):  # the fixed grid (2i + 1) / 200, i < 100
            taus = (2 * torch.arange(100) + 1) / 200
            quantiles = critic(obs[None], action[None], taus)[:, 0]
            return quantiles, torch.full_like(quantiles, 0.01)
        # FQF: the staircase at the proposed fractions, quantiles at their midpoints
        features = critic.state_action_features(obs[None], action[None])
        taus = hook_args[1](features)[0]  # (C, 1, N + 1)
        quantiles = critic(features, (taus[..., 1:] + taus[..., :-1]) / 2)[:, 0]
        return quantiles, (taus[..., 1:] - taus[..., :-1])[:, 0]


def test_critic_distribution_hook(algo):
    """critic_distribution(critic, ..., s, a): the atoms of the critic with the lower Q and their
    weights (summing to 1), and Q their weighted mean; no random number drawn (it must not move the
    training stream)."""
    actor, _, hook_args = small_networks(algo)
    obs = torch.randn(3)
    with torch.no_grad():
        action = actor.act(obs)
    state = torch.get_rng_state()
    atoms, weights, q = algo.critic_distribution(*hook_args, obs, action)
    assert torch.equal(torch.get_rng_state(), state)
    quantiles, expected_weights = expected_distribution(algo, hook_args, obs, action)
    lower = (quantiles * expected_weights).sum(-1).argmin()
    np.testing.assert_allclose(atoms, quantiles[lower].numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(weights, expected_weights[lower].numpy(), rtol=1e-5, atol=1e-7)
    assert weights.sum() == pytest.approx(1.0, abs=1e-6) and (weights > 0).all()
    assert q == pytest.approx(float((atoms * weights).sum()), rel=1e-5, abs=1e-6)
    if algo.__name__.endswith("_fqf"):
        assert weights.std() > 0.01  # unequal steps: the weights are their widths, not 1/N


def test_target_policy_hook(algo):
    """target_policy(obs) -> (the action the Bellman target takes, the term it subtracts): SAC's stochastic
    actor and alpha log pi of its action; TD3's actor plus the clipped smoothing noise, and 0."""
    actor, _, _ = small_networks(algo)
    obs = torch.randn(3)
    if algo.__name__.startswith("algos_sac_"):
        log_alpha = torch.tensor(math.log(0.3))
        torch.manual_seed(5)
        action, term = algo.target_policy(actor, log_alpha, obs)
        torch.manual_seed(5)
        with torch.no_grad():
            expected, log_prob = actor(obs[None])
        assert action.shape == (2,)
        torch.testing.assert_close(action.detach(), expected[0])
        assert float(term.detach()) == pytest.approx(0.3 * log_prob.item(), rel=1e-5)
    else:
        with torch.no_grad():
            action, term = algo.target_policy(actor, 0.0, 0.5, obs)
            assert term == 0.0 and torch.equal(action, actor(obs))  # no noise: the actor's action
            for _ in range(20):
                action, _ = algo.target_policy(actor, 10.0, 0.5, obs)  # large noise: clipped at 0.5, the box at 1
                assert (action - actor(obs)).abs().max() <= 0.5 + 1e-6 and action.abs().max() <= 1.0


def test_calibration_outputs_and_eval_csv_unchanged(algo, tiny_args, tmp_path, read_eval_csv, read_scalars):
    def run(name, episodes):
        train_in_process(algo, dict(tiny_args, env="Pendulum-v1", total_timesteps=120, eval_freq=60,
                                    output_dir=str(tmp_path), run_name=name, calibration_episodes=episodes, gamma=0.9))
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
    to_closed_form = wasserstein1(staircase, np.full(7, 1 / 7), exact_atoms, exact_weights)
    spread = 5 * x
    assert w1 < 0.2 * spread and to_closed_form < 0.2 * spread, (w1, to_closed_form, spread)
    # N = 7 fractions cannot place the 10 % step exactly: the best staircase is |1/7 - 0.1| * 5x away
    assert to_closed_form >= abs(1 / 7 - 0.1) * spread - 1e-3
