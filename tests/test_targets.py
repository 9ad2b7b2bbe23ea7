"""The distributional Bellman targets and the twin-critic choice, on hand-made batches."""

import pytest
import torch

# Three transitions, M = 3 target atoms; row 1 is terminal.
REWARDS = [1.0, -2.0, 0.5]
TERMINATED = [0.0, 1.0, 0.0]
NEXT_ATOMS = [[1.0, 2.0, 3.0], [10.0, 20.0, 30.0], [-1.0, 0.0, 1.0]]
GAMMA = 0.9


def t(rows):
    return torch.tensor(rows, dtype=torch.float64)


def test_td3_bellman_target(td3_algo):
    target = td3_algo.bellman_target(t(REWARDS), t(TERMINATED), t(NEXT_ATOMS), GAMMA)
    expected = t([
        [1.0 + 0.9 * 1.0, 1.0 + 0.9 * 2.0, 1.0 + 0.9 * 3.0],  # r + gamma Z'_j = 1.9, 2.8, 3.7
        [-2.0, -2.0, -2.0],  # terminated: the reward in every atom, Z' (10, 20, 30) ignored
        [0.5 - 0.9, 0.5, 0.5 + 0.9],  # -0.4, 0.5, 1.4
    ])
    torch.testing.assert_close(target, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("gamma", [0.0, 1.0])
def test_td3_bellman_target_gamma_edges(td3_algo, gamma):
    target = td3_algo.bellman_target(t(REWARDS), t(TERMINATED), t(NEXT_ATOMS), gamma)
    keep = t([[1.0], [0.0], [1.0]])  # the non-terminal rows bootstrap
    torch.testing.assert_close(target, t(REWARDS).unsqueeze(-1) + gamma * keep * t(NEXT_ATOMS), rtol=0, atol=1e-12)


@pytest.mark.parametrize("alpha_as_tensor", [False, True], ids=["alpha-float", "alpha-tensor"])
def test_sac_bellman_target(sac_algo, alpha_as_tensor):
    next_log_prob = t([0.5, 3.0, -1.0])
    alpha = torch.tensor(0.2, dtype=torch.float64) if alpha_as_tensor else 0.2
    target = sac_algo.bellman_target(t(REWARDS), t(TERMINATED), t(NEXT_ATOMS), next_log_prob, alpha, GAMMA)
    expected = t([
        # alpha log pi = 0.1: r + gamma (Z'_j - 0.1) = 1 + 0.9 * (0.9, 1.9, 2.9) = 1.81, 2.71, 3.61
        [1.81, 2.71, 3.61],
        # terminated: the reward alone, neither Z' nor the entropy term
        [-2.0, -2.0, -2.0],
        # alpha log pi = -0.2: 0.5 + 0.9 * (-0.8, 0.2, 1.2) = -0.22, 0.68, 1.58
        [-0.22, 0.68, 1.58],
    ])
    torch.testing.assert_close(target, expected, rtol=0, atol=1e-12)


def test_sac_bellman_target_without_entropy_is_td3_form(sac_algo):
    # alpha = 0: the soft target is the plain one, whatever log pi is
    target = sac_algo.bellman_target(t(REWARDS), t(TERMINATED), t(NEXT_ATOMS), t([5.0, -5.0, 7.0]), 0.0, GAMMA)
    expected = t(REWARDS).unsqueeze(-1) + GAMMA * (1 - t(TERMINATED)).unsqueeze(-1) * t(NEXT_ATOMS)
    torch.testing.assert_close(target, expected, rtol=0, atol=1e-12)


def test_lower_critic_atoms_follows_mean(algo):
    # C = 2 critics, B = 4 samples, N = 3 atoms; critic 0 is lower in rows 0 and 2, critic 1 in rows 1 and 3
    critic0 = [[0.0, 1.0, 2.0], [5.0, 6.0, 7.0], [-3.0, -2.0, -1.0], [1.0, 1.0, 1.0]]
    critic1 = [[1.0, 2.0, 3.0], [0.0, 1.0, 2.0], [0.0, 0.0, 0.0], [-4.0, 0.0, 4.5]]
    quantiles = t([critic0, critic1])
    atoms = algo.lower_critic_atoms(quantiles, quantiles.mean(-1))
    torch.testing.assert_close(atoms, t([critic0[0], critic1[1], critic0[2], critic1[3]]), rtol=0, atol=0)


def test_lower_critic_atoms_uses_the_given_q_values(algo):
    # The choice follows q_values, not the plain mean of the atoms (FQF weighs its atoms):
    # here the means would pick critic 0 in every row, the given Q picks critic 1 in rows 1 and 2.
    quantiles = t([[[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]],
                   [[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]])
    q_values = t([[0.0, 5.0, 5.0],
                  [1.0, 2.0, 3.0]])
    atoms = algo.lower_critic_atoms(quantiles, q_values)
    torch.testing.assert_close(atoms, t([[0.0, 0.0], [2.0, 2.0], [3.0, 3.0]]), rtol=0, atol=0)


def test_lower_critic_atoms_three_critics(algo):
    g = torch.Generator().manual_seed(0)
    quantiles = torch.randn(3, 16, 4, generator=g, dtype=torch.float64)
    q_values = quantiles.mean(-1)
    atoms = algo.lower_critic_atoms(quantiles, q_values)
    best = q_values.argmin(0)
    assert len(set(best.tolist())) == 3  # every critic is the lowest somewhere
    for b in range(16):
        torch.testing.assert_close(atoms[b], quantiles[best[b], b], rtol=0, atol=0)
