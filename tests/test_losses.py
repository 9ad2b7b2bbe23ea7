"""The quantile Huber loss of every script (each has its own) and QR's fixed fractions, against hand
computations and a naive reference. (maybe_compile's fallback: tests/test_compiled_update.py.)

    rho^kappa_tau(u) = |tau - 1{u < 0}| * L_kappa(u) / kappa,   u = T_j - theta_i
    L_kappa(u) = u^2 / 2 if |u| <= kappa else kappa (|u| - kappa / 2)
    loss = mean over rows of  sum_i  mean_j  rho^kappa_{tau_i}(u_ij)
"""

import numpy as np
import pytest
import torch

from utils.compile import maybe_compile


def naive_quantile_huber_loss(quantiles, target, taus, kappa):
    """The formula written out on the pairwise (..., B, N, M) tensor, differentiated by autograd."""
    u = target.unsqueeze(-2) - quantiles.unsqueeze(-1)  # u_ij = T_j - theta_i
    weight = (taus.unsqueeze(-1) - (u < 0).to(u.dtype)).abs()
    huber = torch.where(u.abs() <= kappa, 0.5 * u ** 2, kappa * (u.abs() - 0.5 * kappa))
    return (weight * huber / kappa).mean(-1).sum(-1).mean()


def random_case(batch=4, n=5, m=7, leading=(), seed=0):
    """float64 predictions, targets and fractions with errors |u| spread over about [0, 6]."""
    g = torch.Generator().manual_seed(seed)
    quantiles = torch.randn(*leading, batch, n, generator=g, dtype=torch.float64) * 1.5
    target = torch.randn(batch, m, generator=g, dtype=torch.float64) * 1.5
    taus = torch.rand(batch, n, generator=g, dtype=torch.float64).sort(-1).values
    return quantiles, target, taus


def t(rows):
    return torch.tensor(rows, dtype=torch.float64)


# Two rows. Row 0: theta = (0, 1) at tau = (0.25, 0.75) against T = (0.5, -2), i.e.
#   u_0j = (0.5, -2.0) with weights (tau, 1 - tau) = (0.25, 0.75)
#   u_1j = (-0.5, -3.0) with weights (1 - tau, 1 - tau) = (0.25, 0.25)
# Row 1: every u = 0, loss 0; so the result is row 0's loss / 2 (a mean over rows, not a sum).
HAND_QUANTILES = [[0.0, 1.0], [2.0, 2.0]]
HAND_TAUS = [[0.25, 0.75], [0.5, 0.5]]
HAND_TARGET = [[0.5, -2.0], [2.0, 2.0]]
HAND_CASES = {
    # kappa = 0.25 < every |u|: all linear, L = 0.25 (|u| - 0.125)
    #   i=0: 0.25 * 0.25*(0.5-0.125)/0.25 = 0.09375;  0.75 * 0.25*(2-0.125)/0.25 = 1.40625; mean 0.75
    #   i=1: 0.25 * 0.25*(0.5-0.125)/0.25 = 0.09375;  0.25 * 0.25*(3-0.125)/0.25 = 0.71875; mean 0.40625
    #   row 0: 1.15625, over the two rows: 0.578125
    "kappa-below": (0.25, 0.578125),
    # kappa = 1, between the errors: |u| = 0.5 quadratic (L = 0.125), |u| = 2, 3 linear (L = 1.5, 2.5)
    #   i=0: 0.25 * 0.125 = 0.03125;  0.75 * 1.5 = 1.125;  mean 0.578125
    #   i=1: 0.25 * 0.125 = 0.03125;  0.25 * 2.5 = 0.625;  mean 0.328125
    #   row 0: 0.90625, over the two rows: 0.453125
    "kappa-between": (1.0, 0.453125),
    # kappa = 4 > every |u|: all quadratic, L = u^2 / 2 = 0.125, 2, 0.125, 4.5
    #   i=0: 0.25 * 0.125/4 = 0.0078125;  0.75 * 2/4 = 0.375;      mean 0.19140625
    #   i=1: 0.25 * 0.125/4 = 0.0078125;  0.25 * 4.5/4 = 0.28125;  mean 0.14453125
    #   row 0: 0.3359375, over the two rows: 0.16796875
    "kappa-above": (4.0, 0.16796875),
}


@pytest.mark.parametrize("case", HAND_CASES, ids=list(HAND_CASES))
def test_loss_values_by_hand(algo, case):
    kappa, expected = HAND_CASES[case]
    loss = algo.quantile_huber_loss(t(HAND_QUANTILES), t(HAND_TARGET), t(HAND_TAUS), kappa)
    assert loss.shape == ()
    assert loss.item() == pytest.approx(expected, rel=1e-12)


def test_loss_at_kappa_equal_to_errors(algo):
    # theta = 0 at tau = 0.25, T = (0.5, -0.5), kappa = 0.5 = |u|: both branches of L give
    #   0.5^2/2 = 0.125 = 0.5*(0.5 - 0.25);  rho = (0.25 * 0.125 + 0.75 * 0.125) / 0.5 / 2 = 0.125
    loss = algo.quantile_huber_loss(t([[0.0]]), t([[0.5, -0.5]]), t([[0.25]]), 0.5)
    assert loss.item() == pytest.approx(0.125, rel=1e-12)


def test_default_kappa_is_one(algo):
    q, target, taus = t(HAND_QUANTILES), t(HAND_TARGET), t(HAND_TAUS)
    assert algo.quantile_huber_loss(q, target, taus).item() == pytest.approx(HAND_CASES["kappa-between"][1], rel=1e-12)


def test_asymmetry(algo):
    # |u| = 1 = kappa: L = 0.5. Under-estimating (u = +1) costs tau, over-estimating (u = -1) 1 - tau.
    def loss(u, tau):
        return algo.quantile_huber_loss(t([[0.0]]), t([[u]]), t([[tau]]), 1.0).item()

    assert loss(+1.0, 0.9) == pytest.approx(0.45, rel=1e-12)
    assert loss(-1.0, 0.9) == pytest.approx(0.05, rel=1e-12)
    assert loss(+1.0, 0.1) == pytest.approx(0.05, rel=1e-12)
    assert loss(-1.0, 0.1) == pytest.approx(0.45, rel=1e-12)
    # the sign of u swaps the weight: rho_0.9(u) = rho_0.1(-u)
    assert loss(+1.0, 0.9) == pytest.approx(loss(-1.0, 0.1), rel=1e-12)


@pytest.mark.parametrize("kappa", [0.3, 1.0, 5.0])
def test_matches_naive_reference_and_its_gradient(algo, kappa):
    quantiles, target, taus = random_case(seed=1)
    q1 = quantiles.clone().requires_grad_(True)
    q2 = quantiles.clone().requires_grad_(True)
    loss = algo.quantile_huber_loss(q1, target, taus, kappa)
    reference = naive_quantile_huber_loss(q2, target, taus, kappa)
    assert loss.item() == pytest.approx(reference.item(), rel=1e-12)
    # a non-unit upstream gradient, as in `loss * n_critics`
    (3.0 * loss).backward()
    (3.0 * reference).backward()
    torch.testing.assert_close(q1.grad, q2.grad, rtol=1e-10, atol=1e-12)
    assert q1.grad.abs().sum() > 0


@pytest.mark.parametrize("kappa", [0.3, 1.0, 5.0])
def test_gradient_against_finite_differences(algo, kappa):
    quantiles, target, taus = random_case(batch=3, n=4, m=6, seed=2)
    quantiles.requires_grad_(True)
    # central differences in float64 (eps 1e-6) against the closed-form backward; the loss is C^1
    # (L_kappa and the weight switch at u = 0 both have continuous first derivatives)
    assert torch.autograd.gradcheck(lambda q: algo.quantile_huber_loss(q, target, taus, kappa), (quantiles,),
                                    eps=1e-6, atol=1e-8, rtol=1e-6)


def test_target_and_taus_get_no_gradient(algo):
    quantiles, target, taus = random_case(seed=3)
    quantiles.requires_grad_(True)
    target.requires_grad_(True)
    taus.requires_grad_(True)
    algo.quantile_huber_loss(quantiles, target, taus, 1.0).backward()
    assert quantiles.grad is not None
    assert target.grad is None
    assert taus.grad is None


def test_leading_critic_dimension_is_mean_of_per_critic_losses(algo):
    quantiles, target, taus = random_case(leading=(3,), seed=4)  # quantiles (C=3, B, N), target (B, M)
    quantiles.requires_grad_(True)
    stacked = algo.quantile_huber_loss(quantiles, target, taus, 1.0)
    per_critic = [algo.quantile_huber_loss(quantiles[c], target, taus, 1.0) for c in range(3)]
    assert stacked.item() == pytest.approx(sum(p.item() for p in per_critic) / 3, rel=1e-12)
    assert stacked.item() == pytest.approx(naive_quantile_huber_loss(quantiles, target, taus, 1.0).item(), rel=1e-12)
    # and its gradient is that of the naive reference on the broadcast pairwise tensor
    stacked.backward()
    q_ref = quantiles.detach().clone().requires_grad_(True)
    naive_quantile_huber_loss(q_ref, target, taus, 1.0).backward()
    torch.testing.assert_close(quantiles.grad, q_ref.grad, rtol=1e-10, atol=1e-12)


def test_minimiser_is_the_quantiles(algo):
    """Adam on N free values against fresh Exponential(1) samples converges to F^{-1}(tau_hat_i).

    Tolerance 0.05: kappa = 0.01 makes the loss the pinball loss up to a shift of the minimiser far
    below 0.01; the linearly decaying learning rate makes the last iterate an average over roughly
    the last 1e5 samples, and the standard error of a quantile from n samples is
    sqrt(tau (1 - tau) / n) / f(F^{-1}(tau)) = 3 / sqrt(n) ~ 0.01 at tau = 0.9 (the worst fraction,
    density 0.1), so 0.05 is about five standard errors. A wrong loss misses by far more: with
    kappa = 1 the minimiser is 0.3 away at tau = 0.9 (measured), the mirrored asymmetry gives the
    1 - tau quantile (2.2 away), the mean (1.0) is 0.2 away even from the tau = 0.7 quantile 1.20.
    """
    torch.manual_seed(0)
    n, steps, m = 5, 1000, 1000
    taus = (2 * torch.arange(n, dtype=torch.float32) + 1) / (2 * n)  # the fixed fractions
    theta = torch.zeros(1, n, requires_grad=True)
    opt = torch.optim.Adam([theta], lr=0.05)
    schedule = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 1 - k / steps)
    generator = torch.Generator().manual_seed(0)
    for _ in range(steps):
        samples = torch.empty(1, m).exponential_(1.0, generator=generator)  # fresh samples each step
        loss = algo.quantile_huber_loss(theta, samples, taus.unsqueeze(0), 0.01)
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    true_quantiles = -torch.log1p(-taus)  # Exponential(1): F^{-1}(tau) = -log(1 - tau)
    torch.testing.assert_close(theta.detach()[0], true_quantiles, atol=0.05, rtol=0)


@pytest.mark.parametrize("n", [1, 2, 7, 25, 51, 100])
def test_fixed_fractions(qr_algo, n):
    taus = qr_algo.fixed_fractions(n)
    assert taus.shape == (n,)
    expected = (2 * np.arange(n) + 1) / (2 * n)
    np.testing.assert_allclose(taus.double().numpy(), expected, rtol=0, atol=1e-7)


def test_compiled_loss_matches_eager(algo):
    # --compile must not change what is computed: the compiled value and gradient equal the eager
    # ones to float32 rounding (the sums may run in another order)
    quantiles, target, taus = (x.float() for x in random_case(batch=16, n=9, m=9, leading=(2,), seed=4))
    compiled = maybe_compile(algo.quantile_huber_terms, True)
    for kappa in [0.5, 1.0]:
        values = []
        for terms in [algo.quantile_huber_terms, compiled]:
            q = quantiles.clone().requires_grad_(True)
            loss = algo.quantile_huber_loss(q, target, taus, kappa, terms)
            loss.backward()
            values.append((loss.detach(), q.grad))
        torch.testing.assert_close(values[1][0], values[0][0], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(values[1][1], values[0][1], rtol=1e-5, atol=1e-7)
