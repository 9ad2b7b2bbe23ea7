"""bench/experiments/target_weights.py: the bias of FQF's equal target weights, exactly (issue 47)."""

import numpy as np
import pytest

from bench.experiments import target_weights as tw


def test_one_backup_by_hand():
    # N = 2 fractions [0, 0.7, 1] (tau_hat 0.35, 0.85), q = [0, 10], reward 0 w.p. 0.6 and 2 w.p. 0.4,
    # gamma 0.5: the target atoms r + gamma q are 0, 5 (r = 0) and 2, 7 (r = 2).
    taus, q, gamma = np.array([0.0, 0.7, 1.0]), np.array([0.0, 10.0]), 0.5
    rewards, probs = np.array([0.0, 2.0]), np.array([0.6, 0.4])
    # width: P(0) = 0.6 * 0.7 = 0.42, P(2) = 0.28, P(5) = 0.18, P(7) = 0.12 -> CDF 0.42, 0.70, 0.88, 1
    width = tw.backup(q, taus, tw.atom_weights(taus, "width"), gamma, rewards, probs)
    assert width.tolist() == [0.0, 5.0]
    # equal: P(0) = 0.3, P(2) = 0.2, P(5) = 0.3, P(7) = 0.2 -> CDF 0.3, 0.5, 0.8, 1
    equal = tw.backup(q, taus, tw.atom_weights(taus, "equal"), gamma, rewards, probs)
    assert equal.tolist() == [2.0, 7.0]
    # b = (1/2 - 0.7) * 0 + (1/2 - 0.3) * 10 = 2
    assert tw.per_backup_bias(q, taus) == pytest.approx(2.0)
    assert tw.staircase_mean(np.array([2.0, 7.0]), taus) == pytest.approx(0.7 * 2 + 0.3 * 7)


def test_the_backup_is_the_quantile_losss_minimiser():
    # the backup's q'_i minimises E[rho_tau_hat_i(target - x)] over x: no nearby x does better
    rng = np.random.default_rng(0)
    taus = tw.FRACTIONS["top"]
    q = np.sort(rng.normal(5, 2, 7))
    weights = tw.atom_weights(taus, "width")
    new = tw.backup(q, taus, weights, 0.9)
    atoms = (tw.REWARDS[:, None] + 0.9 * q[None, :]).ravel()
    probs = (tw.REWARD_PROBS[:, None] * weights[None, :]).ravel()
    for tau_hat, x in zip((taus[:-1] + taus[1:]) / 2, new):
        def loss(y):
            u = atoms - y
            return probs @ (u * (tau_hat - (u < 0)))
        assert loss(x) <= min(loss(x - 1e-3), loss(x + 1e-3)) + 1e-12


@pytest.fixture(scope="module")
def rows():
    return {(r["gamma"], r["fractions"]): r for r in tw.table([0.9, 0.99])}


def test_equal_weights_bias_the_mean_by_where_the_fractions_crowd(rows):
    for gamma in (0.9, 0.99):
        top, bottom, control = rows[gamma, "top"], rows[gamma, "bottom"], rows[gamma, "equal"]
        assert top["b"] > 0 and top["equal"]["bias"] > 0  # crowded at the top: over-estimates
        assert bottom["b"] < 0 and bottom["equal"]["bias"] < 0  # at the bottom: under-estimates
        assert control["difference"] == 0 and abs(control["b"]) < 1e-9  # equal fractions: the same critic
        for r in (top, bottom):  # width leaves the projection's own error, about QR's at equal fractions
            assert abs(r["width"]["bias"]) < abs(r["equal"]["bias"]) / 3
            assert abs(r["width"]["bias"] - control["width"]["bias"]) < 0.25 * r["true_mean"]


def test_the_bootstrap_carries_b_by_about_gamma_over_one_minus_gamma(rows):
    for gamma in (0.9, 0.99):
        for fractions in ("top", "bottom"):
            r = rows[gamma, fractions]
            assert r["carried"] == pytest.approx(gamma * r["b"] / (1 - gamma))
            assert 0.6 < r["difference"] / r["carried"] < 1.4  # "about": the two fixed points' q differ
        # ten times the horizon, about ten times the difference
        assert 5 < rows[0.99, "top"]["difference"] / rows[0.9, "top"]["difference"] < 20


def test_more_atoms_of_the_same_shape_keep_the_bias():
    # tau_j = F(j / N): b tends to the integral of (1 - F') q(F), not to 0, so the N = 51 critic's
    # equal-weight bias is no smaller than N = 7's, and width's own error shrinks with N
    rows = {(r["n"], r["fractions"]): r for n in (7, 51) for r in tw.table([0.9], tw.shaped_fractions(n))}
    for shape in ("top", "bottom"):
        few, many = rows[7, shape], rows[51, shape]
        assert abs(many["equal"]["bias"]) >= abs(few["equal"]["bias"]) * 0.9
        assert np.sign(many["b"]) == np.sign(few["b"]) == (1 if shape == "top" else -1)
        assert abs(many["width"]["bias"]) < abs(few["width"]["bias"])
    assert rows[51, "equal"]["difference"] == 0
    taus = tw.shaped_fractions(4)
    assert taus["top"].tolist() == [0.0, 1 - 0.75 ** 3, 0.875, 1 - 0.25 ** 3, 1.0]
    assert taus["bottom"].tolist() == [0.0, 0.25 ** 3, 0.125, 0.75 ** 3, 1.0]
