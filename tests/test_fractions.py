"""The fractions of IQN (sampled) and FQF (proposed), against hand computations and known distributions.

IQN:  tau ~ U(0, 1),  phi(tau) = cos(pi i tau), i = 0..n-1;  the quantile head learns F^-1(tau).
FQF:  0 = tau_0 < ... < tau_N = 1,  tau_hat_i = (tau_i + tau_{i+1}) / 2,
      Q = sum_i (tau_{i+1} - tau_i) F^-1(tau_hat_i),
      W1(tau) = sum_i int_{tau_i}^{tau_{i+1}} |F^-1(w) - F^-1(tau_hat_i)| dw,
      dW1/dtau_i = 2 F^-1(tau_i) - F^-1(tau_hat_i) - F^-1(tau_hat_{i-1}).
Every function that is in both the td3_ and the sac_ script is tested in both, and the two must agree.
"""

import math

import numpy as np
import pytest
import torch

from tests.conftest import load_algo
from utils.compile import maybe_compile

IQN_NAMES = ["td3_iqn", "sac_iqn"]
FQF_NAMES = ["td3_fqf", "sac_fqf"]
COSINE_NAMES = IQN_NAMES + FQF_NAMES  # cosine_features is in all four


def exp_quantile(w):
    """Exponential(1): F^-1(w) = -log(1 - w)."""
    return -torch.log1p(-w)


def normal_quantile(w):
    return torch.special.ndtri(w)


# Gauss-Legendre nodes on [-1, 1]; each half segment [tau_i, tau_hat_i], [tau_hat_i, tau_{i+1}] has
# a smooth integrand (the kink of |.| is at tau_hat_i), so the rule converges fast there; only the
# two end segments have the integrable log singularity of F^-1 at 0 or 1.
_GL_X, _GL_W = (torch.from_numpy(a) for a in np.polynomial.legendre.leggauss(2000))


def _integrate(f, a, b):
    """int_a^b f(w) dw, a and b (...,) float64 -> (...,)."""
    half = (b - a).unsqueeze(-1) / 2
    w = (a + b).unsqueeze(-1) / 2 + half * _GL_X
    return (f(w) * _GL_W).sum(-1) * half.squeeze(-1)


def staircase_w1(taus, quantile_fn):
    """W1 between F and its staircase at the midpoints, by numerical integration: taus (N+1,) float64."""
    a, b = taus[:-1], taus[1:]
    m = (a + b) / 2
    qm = quantile_fn(m).unsqueeze(-1)
    left = _integrate(lambda w: (qm - quantile_fn(w)).abs(), a, m)
    right = _integrate(lambda w: (quantile_fn(w) - qm).abs(), m, b)
    return (left + right).sum()


# ---------------------------------------------------------------------------------------------
# IQN
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", COSINE_NAMES)
def test_cosine_features_by_hand(name):
    cosine_features = load_algo(name).cosine_features
    taus = torch.tensor([0.0, 0.5, 1.0, 0.25], dtype=torch.float64)
    r = math.sqrt(0.5)
    expected = torch.tensor([
        # cos(0), cos(pi tau), cos(2 pi tau), cos(3 pi tau)
        [1.0, 1.0, 1.0, 1.0],   # tau = 0
        [1.0, 0.0, -1.0, 0.0],  # tau = 1/2
        [1.0, -1.0, 1.0, -1.0],  # tau = 1
        [1.0, r, 0.0, -r],      # tau = 1/4
    ], dtype=torch.float64)
    out = cosine_features(taus, 4)
    assert out.shape == (4, 4)
    torch.testing.assert_close(out, expected, atol=1e-12, rtol=0)
    # leading dimensions are kept: (2, 2) -> (2, 2, 3); and float32 too
    out = cosine_features(taus.float().reshape(2, 2), 3)
    assert out.shape == (2, 2, 3) and out.dtype == torch.float32
    torch.testing.assert_close(out, expected[:, :3].float().reshape(2, 2, 3), atol=1e-6, rtol=0)
    # n_cosines = 1 is the constant feature alone
    torch.testing.assert_close(cosine_features(taus, 1), torch.ones(4, 1, dtype=torch.float64))


def test_cosine_features_scripts_agree():
    taus = torch.rand(3, 5, generator=torch.Generator().manual_seed(0))
    outs = [load_algo(name).cosine_features(taus, 16) for name in COSINE_NAMES]
    for out in outs[1:]:
        torch.testing.assert_close(out, outs[0], atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", IQN_NAMES)
def test_sample_fractions(name):
    sample_fractions = load_algo(name).sample_fractions
    torch.manual_seed(0)
    taus = sample_fractions(7)
    assert taus.shape == (7,) and taus.dtype == torch.float32
    big = sample_fractions(200_000)
    assert big.shape == (200_000,)
    assert bool((big > 0).all()) and bool((big < 1).all()), "fractions must lie strictly inside (0, 1)"
    # U(0, 1): mean 1/2, variance 1/12 (standard errors ~6.5e-4 and ~2e-4: 8+ sigma margins)
    assert abs(big.mean().item() - 0.5) < 5e-3
    assert abs(big.var().item() - 1 / 12) < 2e-3
    # fresh each call: the target's fractions and the prediction's are drawn by two calls in a
    # critic update; they must differ and be uncorrelated (corr s.e. 1/sqrt(n) ~ 2.2e-3)
    first, second = sample_fractions(200_000), sample_fractions(200_000)
    assert not torch.equal(first, second)
    corr = torch.corrcoef(torch.stack([first, second]))[0, 1].item()
    assert abs(corr) < 0.02, corr
    a, b = sample_fractions(8), sample_fractions(8)
    assert not torch.equal(a, b)


def test_sample_fractions_scripts_agree():
    """Same seed, same draws: the two scripts sample fractions the same way."""
    draws = []
    for name in IQN_NAMES:
        torch.manual_seed(5)
        draws.append(load_algo(name).sample_fractions(1000))
    torch.testing.assert_close(draws[0], draws[1], atol=0, rtol=0)


@pytest.mark.parametrize("name", IQN_NAMES)
def test_iqn_head_learns_exponential_quantiles(name):
    """An IQN critic on one constant input, trained with the quantile Huber loss on Exponential(1)
    samples (512 a step) at fresh fractions each step, recovers F^-1(tau) = -log(1 - tau) on [0.1, 0.9]."""
    m = load_algo(name)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: thread hand-offs on busy cores cost 10x the math
    try:
        _train_and_check_iqn_head(m)
    finally:
        torch.set_num_threads(threads)


def _train_and_check_iqn_head(m):
    torch.manual_seed(0)
    critic = m.ImplicitQuantileCritics(obs_dim=1, act_dim=1, hidden_dim=16, embedding_dim=32,
                                       n_cosines=16, n_critics=1)
    opt = torch.optim.Adam(critic.parameters(), lr=1e-2)
    obs, action = torch.zeros(1, 1), torch.zeros(1, 1)
    for step in range(400):
        taus = m.sample_fractions(32)
        target = torch.empty(1, 512).exponential_(1.0)
        loss = m.quantile_huber_loss(critic(obs, action, taus), target, taus, kappa=0.05)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step == 250:
            for group in opt.param_groups:  # a smaller last step size averages out the sample noise
                group["lr"] = 1e-3
    with torch.no_grad():
        taus = 0.1 + 0.8 * m.sample_fractions(200)  # fresh fractions, not the training ones
        predicted = critic(obs, action, taus)
    assert predicted.shape == (1, 1, 200)
    error = (predicted[0, 0] - exp_quantile(taus)).abs()
    # Tolerance 0.15: F^-1 ranges over [0.105, 2.303] on [0.1, 0.9]. The estimate of the tau
    # quantile from n samples has s.d. sqrt(tau (1 - tau) / n) / f(F^-1(tau)); at tau = 0.9,
    # f = 0.1, so about 3 / sqrt(n). The last 150 Adam steps at lr 1e-3 average tens of thousands of
    # samples, i.e. s.d. ~0.02-0.03 at the top end and far less below (measured: max error 0.04,
    # mean 0.014 for seed 0); kappa = 0.05 biases the quantile
    # by O(kappa^2 f'); a head that did not learn the shape (e.g. a constant at the mean, 1.0) is
    # off by > 0.8 at the ends, and the median 0.69 alone is off by > 0.5 there.
    assert error.max().item() < 0.15, (error.max().item(), taus[error.argmax()].item())
    assert error.mean().item() < 0.05


# ---------------------------------------------------------------------------------------------
# FQF
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", FQF_NAMES)
def test_fqf_q_value_by_hand(name):
    m = load_algo(name)
    taus = torch.tensor([[0.0, 0.2, 0.5, 1.0], [0.0, 0.25, 0.5, 1.0]])
    quantiles = torch.tensor([[1.0, 2.0, 3.0], [-4.0, 0.0, 2.0]])
    q = m.fqf_q_value(taus, quantiles)
    assert q.shape == (2,)
    # 0.2*1 + 0.3*2 + 0.5*3 = 2.3;  0.25*(-4) + 0.25*0 + 0.5*2 = 0
    torch.testing.assert_close(q, torch.tensor([2.3, 0.0]), atol=1e-6, rtol=0)
    # leading dims broadcast: (C, B, N+1), (C, B, N) -> (C, B)
    q2 = m.fqf_q_value(taus.expand(2, 2, 4), torch.stack([quantiles, 2 * quantiles]))
    torch.testing.assert_close(q2, torch.tensor([[2.3, 0.0], [4.6, 0.0]]), atol=1e-6, rtol=0)
    # equal fractions: Q is the plain mean of the quantiles
    torch.testing.assert_close(m.fqf_q_value(torch.linspace(0, 1, 5).unsqueeze(0),
                                             torch.tensor([[1.0, 2.0, 3.0, 6.0]])), torch.tensor([3.0]))
    # midpoints of the hand-made fractions
    torch.testing.assert_close(m.midpoint_fractions(taus),
                               torch.tensor([[0.1, 0.35, 0.75], [0.125, 0.375, 0.75]]))


@pytest.mark.parametrize("name", FQF_NAMES)
@pytest.mark.parametrize("quantile_fn", [exp_quantile, normal_quantile], ids=["exponential", "normal"])
def test_fraction_gradient_is_w1_derivative(name, quantile_fn):
    m = load_algo(name)
    taus = torch.tensor([0.0, 0.07, 0.2, 0.45, 0.5, 0.81, 0.93, 1.0], dtype=torch.float64)
    tau_hats = m.midpoint_fractions(taus)
    grad = m.fraction_gradient(quantile_fn(taus[1:-1]).unsqueeze(0), quantile_fn(tau_hats).unsqueeze(0))
    assert grad.shape == (1, len(taus) - 2)
    h = 1e-5
    numeric = []
    for i in range(1, len(taus) - 1):
        up, down = taus.clone(), taus.clone()
        up[i] += h
        down[i] -= h
        numeric.append((staircase_w1(up, quantile_fn) - staircase_w1(down, quantile_fn)) / (2 * h))
    numeric = torch.stack(numeric)
    torch.testing.assert_close(grad[0], numeric, atol=1e-5, rtol=1e-4)


def test_fraction_functions_scripts_agree():
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 3, 6, generator=g)
    q_taus, q_hat = torch.randn(2, 3, 5, generator=g), torch.randn(2, 3, 6, generator=g)
    outs = []
    for name in FQF_NAMES:
        m = load_algo(name)
        taus, entropy = m.propose_fractions(logits)
        grad = m.fraction_gradient(q_taus, q_hat)
        outs.append((taus, entropy, m.midpoint_fractions(taus), m.fqf_q_value(taus, q_hat), grad,
                     m.fraction_loss(taus, grad, entropy, 0.1)))
    for a, b in zip(*outs):
        torch.testing.assert_close(a, b, atol=0, rtol=0)


def _check_fractions(taus, n):
    assert taus.shape[-1] == n + 1
    assert bool((taus[..., 0] == 0.0).all()), "the first fraction must be exactly 0"
    assert bool((taus[..., -1] == 1.0).all()), "the last fraction must be exactly 1"
    assert bool((taus[..., 1:] > taus[..., :-1]).all()), "fractions must be strictly increasing"


@pytest.mark.parametrize("name", FQF_NAMES)
@pytest.mark.parametrize("scale", [1.0, 30.0, 1e4])
@pytest.mark.parametrize("n", [2, 8, 64])
def test_propose_fractions_are_ordered(name, scale, n):
    m = load_algo(name)
    torch.manual_seed(n)
    logits = torch.randn(3, 4, n) * scale
    logits[0, 0] = torch.arange(n) * scale  # monotone logits: mass piled on the last fraction
    logits[0, 1] = -torch.arange(n) * scale  # and on the first
    taus, entropy = m.propose_fractions(logits)
    assert taus.shape == (3, 4, n + 1) and entropy.shape == (3, 4)
    assert taus.dtype == torch.float32
    _check_fractions(taus, n)
    assert bool((entropy >= 0).all()) and bool((entropy <= math.log(n) + 1e-5).all())
    # zero logits: equal fractions and the maximal entropy log N
    taus0, entropy0 = m.propose_fractions(torch.zeros(n))
    torch.testing.assert_close(taus0, torch.linspace(0, 1, n + 1), atol=1e-6, rtol=0)
    torch.testing.assert_close(entropy0, torch.tensor(math.log(n)), atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", FQF_NAMES)
def test_fraction_proposals_module_ordered(name):
    m = load_algo(name)
    torch.manual_seed(0)
    fpn = m.FractionProposals(embedding_dim=6, n_quantiles=8, n_critics=2)
    features = torch.randn(2, 5, 6)
    taus, entropy = fpn(features)
    assert taus.shape == (2, 5, 9) and entropy.shape == (2, 5)
    _check_fractions(taus, 8)
    # starts near equal fractions
    torch.testing.assert_close(taus, torch.linspace(0, 1, 9).expand(2, 5, 9), atol=0.02, rtol=0)
    with torch.no_grad():  # extreme logits
        fpn.logits.weight.normal_().mul_(1e4)
    taus, _ = fpn(features * 10)
    _check_fractions(taus, 8)


@pytest.mark.parametrize("name", FQF_NAMES)
def test_trained_fractions_beat_equal_fractions(name):
    """Learnable logits, optimised with the fraction_gradient surrogate loss on Exponential(1)'s
    staircase, move the fractions so that the staircase's W1 error drops below equal fractions'."""
    m = load_algo(name)
    torch.manual_seed(0)
    n = 8
    logits = torch.zeros(1, n, requires_grad=True)
    opt = torch.optim.Adam([logits], lr=0.05)
    for _ in range(300):
        taus, entropy = m.propose_fractions(logits)
        with torch.no_grad():
            grad = m.fraction_gradient(exp_quantile(taus[..., 1:-1]), exp_quantile(m.midpoint_fractions(taus)))
        loss = m.fraction_loss(taus, grad, entropy, 0.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    taus = m.propose_fractions(logits.detach())[0][0].double()
    _check_fractions(taus, n)
    equal = staircase_w1(torch.linspace(0, 1, n + 1, dtype=torch.float64), exp_quantile).item()
    learned = staircase_w1(taus, exp_quantile).item()
    assert learned < 0.9 * equal, (learned, equal, taus)
    # at the optimum dW1/dtau_i = 0: the learned fractions are (nearly) stationary
    final_grad = m.fraction_gradient(exp_quantile(taus[1:-1]), exp_quantile(m.midpoint_fractions(taus)))
    assert final_grad.abs().max().item() < 0.05, final_grad
    # the heavy right tail pulls the fractions towards 1: the widest steps are at the left
    widths = taus[1:] - taus[:-1]
    assert widths[0] > widths[-1]


@pytest.mark.parametrize("name", FQF_NAMES)
def test_fqf_critic_is_its_formula_compiled_or_not(name):
    """F^-1_c(s, a, tau) = w_c . (psi_c(s, a) * ReLU(W_c cos(pi i tau) + b_c)) + b_c, written out
    per critic with nn.functional; the critic under --compile gives the same values and gradients."""
    m = load_algo(name)
    torch.manual_seed(0)
    critic = m.ImplicitQuantileCritics(obs_dim=3, act_dim=2, hidden_dim=8, embedding_dim=6, n_cosines=5, n_critics=2)
    obs, action = torch.randn(4, 3), torch.randn(4, 2)
    taus = torch.rand(2, 4, 7)
    features = critic.state_action_features(obs, action)
    expected = torch.stack([
        (features[c].unsqueeze(1) * torch.relu(m.cosine_features(taus[c], 5) @ critic.fraction_embedding[0].weight[c]
                                               + critic.fraction_embedding[0].bias[c])) @ critic.out.weight[c][:, 0]
        + critic.out.bias[c, 0, 0]
        for c in range(2)])
    torch.testing.assert_close(critic(features, taus), expected)

    results = []
    for quantile_fn in [critic, maybe_compile(critic, True)]:
        critic.zero_grad()
        out = quantile_fn(critic.state_action_features(obs, action), taus)
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        results.append([out.detach()] + [p.grad.clone() for p in critic.parameters()])
    for compiled, eager in zip(results[1], results[0]):
        torch.testing.assert_close(compiled, eager, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", IQN_NAMES + FQF_NAMES)
def test_merge_hidden_layer_is_its_formula(name):
    """--merge-hidden-dim H: Z_c(s, a, tau) = w_c . ReLU(V_c (psi_c(s, a) * phi_c(tau)) + v_c) + b_c,
    written out per critic with nn.functional, at fractions of each row's own; the IQN critic also at
    fractions shared by the rows and at a pool with each row's index, which give the same values as
    the rows' own fractions. Without the flag the critic has no such layer (H = 0: nothing added)."""
    m = load_algo(name)
    torch.manual_seed(0)
    dims = dict(obs_dim=3, act_dim=2, hidden_dim=8, embedding_dim=6, n_cosines=5, n_critics=2)
    assert m.ImplicitQuantileCritics(**dims).after_merge is None
    critic = m.ImplicitQuantileCritics(**dims, merge_hidden_dim=4)
    obs, action = torch.randn(5, 3), torch.randn(5, 2)

    def by_hand(taus):  # taus (C, B, K) -> (C, B, K)
        out = []
        for c in range(2):
            psi = torch.tanh(torch.tanh(torch.cat([obs, action], -1) @ critic.features[0].weight[c]
                                        + critic.features[0].bias[c]) @ critic.features[2].weight[c] + critic.features[2].bias[c])
            phi = torch.relu(m.cosine_features(taus[c], 5) @ critic.fraction_embedding[0].weight[c]
                             + critic.fraction_embedding[0].bias[c])  # (B, K, E)
            hidden = torch.relu((psi.unsqueeze(1) * phi) @ critic.after_merge[0].weight[c] + critic.after_merge[0].bias[c])
            out.append(hidden @ critic.out.weight[c][:, 0] + critic.out.bias[c, 0, 0])
        return torch.stack(out)

    rows = torch.rand(5, 7)
    if name in FQF_NAMES:
        taus = rows.expand(2, 5, 7)
        out = critic(critic.state_action_features(obs, action), taus)
        torch.testing.assert_close(out, by_hand(taus))
        out.sum().backward()  # the layer learns: the loss reaches its weights
        assert critic.after_merge[0].weight.grad.abs().sum() > 0
        return
    torch.testing.assert_close(critic(obs, action, rows), by_hand(rows.expand(2, 5, 7)))  # each row its own
    shared = torch.rand(7)
    torch.testing.assert_close(critic(obs, action, shared), by_hand(shared.expand(2, 5, 7)))
    pool, index = torch.rand(16), torch.randint(0, 16, (5, 7))
    torch.testing.assert_close(critic(obs, action, pool, index), by_hand(pool[index].expand(2, 5, 7)))


@pytest.mark.parametrize("name", IQN_NAMES + FQF_NAMES)
def test_a_run_with_the_merge_hidden_layer(name, tmp_path):
    """A run with --merge-hidden-dim ends, and model.pt holds the layer and its width; for sac_iqn in the
    ladder rung's form (--fraction-sampling fixed)."""
    from tests.conftest import tiny_for, train_in_process

    m = load_algo(name)
    extra = dict(fraction_sampling="fixed") if name == "sac_iqn" else {}
    args = dict(tiny_for(name), env="Pendulum-v1", total_timesteps=80, learning_starts=50, eval_freq=80,
                merge_hidden_dim=8, compile=False, output_dir=str(tmp_path), run_name="run", **extra)
    torch.manual_seed(args.get("seed", 1))
    summary = train_in_process(m, args)
    assert math.isfinite(summary["final_mean_return"])
    model = torch.load(tmp_path / "run" / "model.pt", weights_only=True)
    assert model["merge_hidden_dim"] == 8
    assert model["critic"]["after_merge.0.weight"].shape == (2, 32, 8) and model["critic"]["out.weight"].shape == (2, 8, 1)
