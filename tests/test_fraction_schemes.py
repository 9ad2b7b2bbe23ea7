"""IQN's --fraction-sampling schemes and FQF's --target-atom-weights (issue 11).

IQN draws its fractions per row: each transition of the batch has N fractions of its own. The
schemes: `per-row` (exactly that), `pool` (each row its own N of a fresh stratified pool of P,
the default) and `shared` (one set for the whole batch, kept for comparison).
FQF's target atoms can weigh 1/N each (`equal`) or the width of their step (`width`): with
`width` the target is the staircase distribution of the target critic. FQF's target critics can be
read at the fractions proposed for (s', a') (`--target-fractions next`) or at the prediction's own
tau_hat of (s, a) (`shared`, FQF's Algorithm 1; issue 37).
"""

import json

import numpy as np
import pytest
import torch

from tests.conftest import cli_flags, load_algo, load_bench, tiny_for, train_in_process

IQN_NAMES = ["td3_iqn", "sac_iqn"]
FQF_NAMES = ["td3_fqf", "sac_fqf"]
SCHEMES = ["per-row", "pool", "shared"]


@pytest.fixture(autouse=True)
def one_thread():
    """Small tensors: thread hand-offs on 2 busy cores cost more than the math."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def draws(m, scheme, n_draws, rows, n, pool_size=64):
    """n_draws draws of each row's fractions: (n_draws, rows, n)."""
    out = []
    for _ in range(n_draws):
        taus, index = m.draw_fractions(scheme, rows, n, pool_size)
        out.append(m.row_fractions(taus, index).expand(rows, n))
    return torch.stack(out)


def uniform_ks(x: torch.Tensor) -> float:
    """Kolmogorov-Smirnov distance of the sample x to U(0, 1)."""
    x = x.flatten().sort().values.double()
    n = x.numel()
    i = torch.arange(1, n + 1, dtype=torch.float64)
    return max((i / n - x).max().item(), (x - (i - 1) / n).max().item())


# ---------------------------------------------------------------------------------------------
# The samplers
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", IQN_NAMES)
@pytest.mark.parametrize("scheme", SCHEMES)
def test_each_fraction_is_uniform(name, scheme):
    m = load_algo(name)
    torch.manual_seed(0)
    x = draws(m, scheme, 400, rows=16, n=5)
    assert bool((x > 0).all()) and bool((x < 1).all()), "fractions must lie strictly inside (0, 1)"
    # every (row, slot) position is U(0, 1) over the draws; KS 1% critical value at n = 400 is 0.081
    for row, slot in [(0, 0), (7, 3), (15, 4)]:
        assert uniform_ks(x[:, row, slot]) < 0.1, (row, slot)
    # row 0's 5 x 400 fractions together (1% critical value 0.036 for independent ones)
    assert uniform_ks(x[:, 0]) < 0.045


@pytest.mark.parametrize("name", IQN_NAMES)
@pytest.mark.parametrize("scheme", SCHEMES)
def test_rows_are_independent_only_unless_shared(name, scheme):
    """Row 0's and row 1's fractions, over many draws: uncorrelated per row and in a pool, equal when shared."""
    m = load_algo(name)
    torch.manual_seed(1)
    x = draws(m, scheme, 2000, rows=2, n=3)
    corr = torch.corrcoef(torch.stack([x[:, 0].flatten(), x[:, 1].flatten()]))[0, 1].item()
    if scheme == "shared":
        assert torch.equal(x[:, 0], x[:, 1])
    else:
        assert abs(corr) < 0.06, corr  # s.e. 1/sqrt(6000) = 0.013
        assert not torch.equal(x[:, 0], x[:, 1])


@pytest.mark.parametrize("name", IQN_NAMES)
@pytest.mark.parametrize("scheme", SCHEMES)
def test_target_fractions_independent_of_prediction(name, scheme):
    """The target's draw and the prediction's are two draws of an update: independent of each other."""
    m = load_algo(name)
    torch.manual_seed(2)
    pairs = [(draws(m, scheme, 1, 8, 4)[0], draws(m, scheme, 1, 8, 4)[0]) for _ in range(3000)]
    # row 0 of each draw (shared rows are copies of each other): 12,000 pairs, s.e. of corr 0.009
    first = torch.stack([a[0] for a, _ in pairs]).flatten()
    second = torch.stack([b[0] for _, b in pairs]).flatten()
    assert abs(torch.corrcoef(torch.stack([first, second]))[0, 1].item()) < 0.045
    assert not torch.equal(first, second)


@pytest.mark.parametrize("name", IQN_NAMES)
def test_pool_is_stratified_and_index_in_range(name):
    m = load_algo(name)
    torch.manual_seed(3)
    pool = m.stratified_pool(100)
    k = torch.arange(100)
    assert pool.shape == (100,)
    assert bool((pool > k / 100).all()) and bool((pool < (k + 1) / 100).all()), "p_k must lie in its stratum"
    taus, index = m.draw_fractions("pool", 32, 7, 100)
    assert taus.shape == (100,) and index.shape == (32, 7)
    assert index.dtype == torch.int64 and int(index.min()) >= 0 and int(index.max()) < 100
    assert torch.equal(m.row_fractions(taus, index), taus[index])
    # the other schemes' shapes: per row (rows, n), shared (n,), neither with an index
    taus, index = m.draw_fractions("per-row", 32, 7, 100)
    assert taus.shape == (32, 7) and index is None
    taus, index = m.draw_fractions("shared", 32, 7, 100)
    assert taus.shape == (7,) and index is None


def test_samplers_scripts_agree():
    """Same seed, same draws in td3_iqn and sac_iqn, for every scheme."""
    for scheme in SCHEMES:
        out = []
        for name in IQN_NAMES:
            torch.manual_seed(9)
            out.append(draws(load_algo(name), scheme, 3, 4, 5))
        torch.testing.assert_close(out[0], out[1], atol=0, rtol=0)


# ---------------------------------------------------------------------------------------------
# The critic at each scheme's fractions
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", IQN_NAMES)
def test_critic_paths_agree(name):
    """The three ways the critic takes fractions are one function: at a pool with an index, per row,
    and shared, each row's quantiles (and their gradients) are the same to float tolerance."""
    m = load_algo(name)
    torch.manual_seed(4)
    critic = m.ImplicitQuantileCritics(5, 2, 16, 24, 8, 2).double()
    obs, action = torch.randn(6, 5, dtype=torch.float64), torch.randn(6, 2, dtype=torch.float64)
    pool = m.stratified_pool(40).double()
    index = torch.randint(40, (6, 3))
    at_pool = critic(obs, action, pool, index)
    per_row = critic(obs, action, pool[index])
    assert at_pool.shape == per_row.shape == (2, 6, 3)
    torch.testing.assert_close(at_pool, per_row, atol=1e-12, rtol=0)
    # shared taus are per-row taus that happen to be equal in every row
    shared = pool[:3]
    torch.testing.assert_close(critic(obs, action, shared), critic(obs, action, shared.expand(6, 3)), atol=1e-12, rtol=0)
    # the pool path's gradients (through the gather and the one matmul) are the per-row path's
    grads = []
    for out in (lambda: critic(obs, action, pool, index), lambda: critic(obs, action, pool[index])):
        critic.zero_grad()
        (out() * torch.arange(18, dtype=torch.float64).reshape(1, 6, 3)).sum().backward()
        grads.append([p.grad.clone() for p in critic.parameters()])
    for g_pool, g_row in zip(*grads):
        torch.testing.assert_close(g_pool, g_row, atol=1e-10, rtol=0)


def test_gradient_variance_order():
    """The variance comparison of bench/experiments/fraction_variance.py on a small critic: a fixed, roughly
    calibrated critic and a fixed batch, many draws of the fractions; the variance of the critic
    gradient is about that of exact per-row IQN with the pool, and many times larger when shared."""
    bench = load_bench("experiments.fraction_variance")
    m = load_algo("sac_iqn")
    critic = bench.fitted_critic(m, hidden=32, embedding=32, fit_steps=150, batch=128, n=8)
    var = {s: bench.gradient_variance(m, critic, s, n=8, draws=80, batch=128, pool_size=256) for s in SCHEMES}
    ratio_pool, ratio_shared = var["pool"] / var["per-row"], var["shared"] / var["per-row"]
    assert 0.6 < ratio_pool < 1.6, var
    assert ratio_shared > 10, var


# ---------------------------------------------------------------------------------------------
# FQF: target atom weights
# ---------------------------------------------------------------------------------------------


def _fitted_quantiles(m, target, target_weights, taus, kappa=1e-4, grid=None):
    """argmin over theta of each fraction's quantile Huber loss against the fixed target atoms, on a
    fine grid: where the loss's gradient (from quantile_huber_terms) turns non-negative.
    target (M,), target_weights (M,) or None, taus (N,) -> (N,)."""
    grid = torch.linspace(-3, 3, 60001, dtype=torch.float64) if grid is None else grid
    n = taus.shape[0]
    quantiles = grid.unsqueeze(-1).expand(-1, n)  # every row of the grid: theta_i = g for all i
    weights = None if target_weights is None else target_weights.expand(grid.shape[0], -1)
    _, grad = m.quantile_huber_terms(quantiles, target.expand(grid.shape[0], -1), taus.expand_as(quantiles),
                                     kappa, weights)
    first_nonneg = (grad >= 0).double().argmax(0)  # the loss is convex in theta: its gradient rises
    return grid[first_nonneg]


@pytest.mark.parametrize("name", FQF_NAMES)
def test_width_weights_recover_the_staircase(name):
    """A staircase target at unequal fractions: width weights make quantile regression at the
    staircase's own midpoints recover its levels exactly, and so its mean; equal weights do not."""
    m = load_algo(name)
    taus = torch.tensor([0.0, 0.05, 0.15, 0.4, 0.8, 1.0], dtype=torch.float64)  # unequal steps
    levels = torch.tensor([-2.0, -1.0, 0.0, 0.5, 2.0], dtype=torch.float64)
    widths = m.fraction_widths(taus)
    torch.testing.assert_close(widths, torch.tensor([0.05, 0.1, 0.25, 0.4, 0.2], dtype=torch.float64))
    tau_hats = m.midpoint_fractions(taus)
    step = 6 / 60000
    fit_width = _fitted_quantiles(m, levels, widths, tau_hats)
    torch.testing.assert_close(fit_width, levels, atol=2 * step + 1e-4, rtol=0)
    true_mean = (widths * levels).sum()
    assert abs(m.fqf_q_value(taus, fit_width) - true_mean) < 1e-3
    # equal weights: the target is 1/5 on each level, whose tau_hat-quantiles are other levels
    fit_equal = _fitted_quantiles(m, levels, None, tau_hats)
    # F_equal^-1 at 0.025, 0.1, 0.275, 0.6, 0.9 = levels 0, 0, 1, 3, 4 (quantile of 5 equal atoms)
    torch.testing.assert_close(fit_equal, levels[[0, 0, 1, 3, 4]], atol=2 * step + 1e-4, rtol=0)
    assert abs(m.fqf_q_value(taus, fit_equal) - true_mean) > 0.3


@pytest.mark.parametrize("name", FQF_NAMES)
def test_equal_weights_are_the_default_loss(name):
    """Explicit weights 1/M give the default loss (value and gradient); weights enter as w_j."""
    m = load_algo(name)
    torch.manual_seed(5)
    quantiles = torch.randn(2, 4, 3, dtype=torch.float64, requires_grad=True)
    target, taus = torch.randn(4, 6, dtype=torch.float64), torch.rand(2, 4, 3, dtype=torch.float64)
    default = m.quantile_huber_loss(quantiles, target, taus)
    (g_default,) = torch.autograd.grad(default, quantiles)
    equal = m.quantile_huber_loss(quantiles, target, taus, target_weights=torch.full((4, 6), 1 / 6, dtype=torch.float64))
    (g_equal,) = torch.autograd.grad(equal, quantiles)
    torch.testing.assert_close(equal, default, atol=1e-12, rtol=0)
    torch.testing.assert_close(g_equal, g_default, atol=1e-12, rtol=0)
    # a weight on one atom alone is the loss against that atom alone
    one_hot = torch.zeros(4, 6, dtype=torch.float64)
    one_hot[:, 2] = 1
    torch.testing.assert_close(m.quantile_huber_loss(quantiles, target, taus, target_weights=one_hot),
                               m.quantile_huber_loss(quantiles, target[:, 2:3], taus), atol=1e-12, rtol=0)
    # and the custom gradient is autograd's through the formula, with weights
    w = torch.rand(4, 6, dtype=torch.float64)
    w = w / w.sum(-1, keepdim=True)
    torch.autograd.gradcheck(lambda q: m.quantile_huber_loss(q, target, taus, target_weights=w), (quantiles,))


# ---------------------------------------------------------------------------------------------
# The flags, end to end
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name,flags", [
    ("td3_iqn", dict(fraction_sampling="per-row")), ("sac_iqn", dict(fraction_sampling="shared")),
    ("sac_iqn", dict(fraction_sampling="pool", fraction_pool=16)), ("sac_iqn", dict(fraction_sampling="fixed")),
    ("td3_iqn", dict(fraction_sampling="fixed")), ("sac_iqn", dict(target_policy_fractions="fixed")),
    ("td3_fqf", dict(target_atom_weights="width")), ("sac_fqf", dict(target_atom_weights="width")),
    ("td3_fqf", dict(target_fractions="shared")), ("sac_fqf", dict(target_fractions="shared", target_atom_weights="width")),
])
def test_flags_parse_run_and_are_recorded(name, flags, tmp_path):
    """The flags as the command line gives them (tyro, as main() reads them), then a run with them."""
    import tyro

    m = load_algo(name)
    parsed = tyro.cli(m.Args, args=cli_flags(**flags))
    assert {key: getattr(parsed, key) for key in flags} == flags
    train_in_process(m, dict(tiny_for(name), env="Pendulum-v1", total_timesteps=150, eval_freq=150,
                             output_dir=str(tmp_path), run_name="run", **flags))
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    for key, value in flags.items():
        assert config[key] == value
    assert (tmp_path / "run" / "summary.json").exists()


@pytest.mark.parametrize("name,flag,value", [("sac_iqn", "--fraction-sampling", "rows"),
                                             ("sac_fqf", "--target-atom-weights", "widths"),
                                             ("td3_fqf", "--target-fractions", "same")])
def test_unknown_choice_is_refused(name, flag, value, capsys):
    """tyro refuses a value outside the choices (its own message, exit 2), before any run starts."""
    import tyro

    with pytest.raises(SystemExit) as exit_:
        tyro.cli(load_algo(name).Args, args=["--env", "Pendulum-v1", flag, value])
    assert exit_.value.code == 2
    assert value in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# --fraction-sampling fixed: the implicit network at QR's fractions (issue 30's first rung)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", IQN_NAMES)
def test_fixed_fractions_are_sac_qrs_bit_for_bit(name):
    """`fixed` gives sac_qr's (2i + 1) / (2N), bit for bit, at every draw, and draws no random number."""
    m, qr = load_algo(name), load_algo("sac_qr")
    for n in (1, 7, 25, 100):
        state = torch.get_rng_state()
        taus, index = m.draw_fractions("fixed", 16, n, 128)
        assert index is None and torch.equal(torch.get_rng_state(), state)
        assert taus.dtype == torch.float32 and torch.equal(taus, qr.fixed_fractions(n))
    assert torch.equal(m.draw_fractions("fixed", 16, 7, 128)[0], torch.tensor([1, 3, 5, 7, 9, 11, 13]) / 14)


@pytest.mark.parametrize("name", IQN_NAMES)
@pytest.mark.parametrize("sampling,outside", [("fixed", "as-training"), ("pool", "fixed")])
def test_fixed_fractions_in_prediction_target_and_actor(name, sampling, outside, tmp_path, monkeypatch):
    """`--fraction-sampling fixed`: every pass (prediction N, target N', actor K) at QR's fractions;
    `--target-policy-fractions fixed`: the target's and the actor's, while the prediction's stay sampled."""
    m, qr = load_algo(name), load_algo("sac_qr")
    calls, draw = [], m.draw_fractions

    def recording(scheme, rows, n, pool_size, device=None, sampler=None):
        taus, index = draw(scheme, rows, n, pool_size, device, sampler)
        calls.append((scheme, n, sampler, index, taus))
        return taus, index

    monkeypatch.setattr(m, "draw_fractions", recording)
    steps, starts = 60, 50
    train_in_process(m, dict(tiny_for(name), env="Pendulum-v1", total_timesteps=steps, learning_starts=starts,
                             eval_freq=steps, n_quantiles=5, n_target_quantiles=3, n_policy_quantiles=4,
                             fraction_sampling=sampling, target_policy_fractions=outside, compile=False,
                             output_dir=str(tmp_path), run_name="run"))
    assert {n for _, n, *_ in calls} == {5, 3, 4}  # prediction, target, actor
    assert len(calls) >= 2 * (steps - starts)
    for scheme, n, sampler, index, taus in calls:
        if n == 5 and sampling == "pool":  # the loss's prediction: sampled from the pool
            assert scheme == "pool" and index is not None and not torch.equal(taus, qr.fixed_fractions(taus.numel()))
            continue
        assert scheme == "fixed" and sampler is None and index is None
        assert torch.equal(taus, qr.fixed_fractions(n))


@pytest.mark.parametrize("name", IQN_NAMES)
def test_fixed_fractions_refuse_a_forced_distribution(name):
    from utils.checks import UserError

    m = load_algo(name)
    for flags in (dict(tau_sampling="beta:2,2"), dict(tau_sampling_target="clustered:3")):
        with pytest.raises(UserError, match="--fraction-sampling fixed"):
            m.check_args(m.Args(env="Pendulum-v1", fraction_sampling="fixed", **flags))
    with pytest.raises(UserError, match="--target-policy-fractions fixed takes no --tau-sampling-target"):
        m.check_args(m.Args(env="Pendulum-v1", target_policy_fractions="fixed", tau_sampling_target="beta:2,2"))
    m.check_args(m.Args(env="Pendulum-v1", target_policy_fractions="fixed", tau_sampling="beta:2,2"))  # the loss's may be forced


@pytest.mark.parametrize("name", IQN_NAMES)
def test_calibration_reads_a_fixed_fraction_critic_at_its_fractions(name):
    """Under `fixed` the calibration's Z(s0, a0) is the critic at its N training fractions (read between
    them it is not what it learned); otherwise at the 100-point grid."""
    m = load_algo(name)
    torch.manual_seed(0)
    critic = m.ImplicitQuantileCritics(3, 1, 16, 8, 8, 2)
    obs, action = torch.randn(3), torch.randn(1)
    atoms, weights, q = m.critic_distribution(critic, obs, action, n_fractions=7)
    expected = critic(obs.unsqueeze(0), action.unsqueeze(0), load_algo("sac_qr").fixed_fractions(7))[:, 0]
    lower = expected.mean(-1).argmin()
    np.testing.assert_array_equal(atoms, expected[lower].detach().numpy())
    assert weights.tolist() == [1 / 7] * 7 and q == pytest.approx(float(expected[lower].mean()))
    assert len(m.critic_distribution(critic, obs, action)[0]) == 100


@pytest.mark.parametrize("base", ["td3", "sac"])
def test_fqf_at_equal_fractions_is_the_implicit_critic_at_fixed_ones(base):
    """At equal proposals FQF is the rung `iqn_fixed` (quantile-gap.md): the same network (one state
    dict loads into both) gives the same quantiles at the midpoints (2i + 1) / (2N), its staircase Q
    is their mean, and its loss (equal target weights) is IQN's, value and gradient."""
    iqn, fqf = load_algo(f"{base}_iqn"), load_algo(f"{base}_fqf")
    torch.manual_seed(0)
    critics, rows, n, obs_dim, act_dim = 2, 32, 7, 5, 2
    implicit = iqn.ImplicitQuantileCritics(obs_dim, act_dim, 16, 16, 8, critics)
    learned = fqf.ImplicitQuantileCritics(obs_dim, act_dim, 16, 16, 8, critics)
    learned.load_state_dict(implicit.state_dict())
    obs, actions = torch.randn(rows, obs_dim), torch.rand(rows, act_dim) * 2 - 1
    equal = torch.linspace(0, 1, n + 1).expand(critics, rows, n + 1)  # (C, B, N+1)
    midpoints = fqf.midpoint_fractions(equal)  # (C, B, N)
    torch.testing.assert_close(midpoints, iqn.fixed_fractions(n).expand(critics, rows, n), rtol=0, atol=1e-7)
    quantiles = implicit(obs, actions, iqn.fixed_fractions(n))  # (C, B, N)
    torch.testing.assert_close(learned(learned.state_action_features(obs, actions), midpoints), quantiles)
    torch.testing.assert_close(fqf.fqf_q_value(equal, quantiles), quantiles.mean(-1))

    predicted = torch.randn(critics, rows, n, requires_grad=True)
    target = 3 * torch.randn(rows, n)
    taus = iqn.fixed_fractions(n).expand(critics, rows, n)
    loss_iqn, loss_fqf = (m.quantile_huber_loss(predicted, target, taus, 1.0) for m in (iqn, fqf))
    assert loss_fqf.item() == loss_iqn.item() and loss_iqn.item() > 0
    assert torch.equal(*(torch.autograd.grad(loss, predicted)[0] for loss in (loss_iqn, loss_fqf)))


# ---------------------------------------------------------------------------------------------
# --target-fractions shared: FQF's Algorithm 1, the target read at the prediction's fractions (issue 37)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", FQF_NAMES)
def test_shared_target_atoms_by_hand(name):
    """Per online critic c, the target critic whose Q at c's staircase is lower supplies c's atoms."""
    m = load_algo(name)
    taus = torch.tensor([[[0.0, 0.25, 1.0]], [[0.0, 0.5, 1.0]]])  # (C, B, N+1) = (2, 1, 3)
    # (C', B, C * N): target critic k at critic 0's tau_hat (first 2), then at critic 1's
    next_quantiles = torch.tensor([[[1.0, 3.0, 2.0, 4.0]], [[0.0, 5.0, 1.0, 2.0]]])
    # critic 0: Q'_0 = 0.25 * 1 + 0.75 * 3 = 2.5 < Q'_1 = 0.75 * 5 = 3.75 -> target critic 0's [1, 3];
    # critic 1: Q'_0 = 0.5 * 2 + 0.5 * 4 = 3 > Q'_1 = 0.5 * 1 + 0.5 * 2 = 1.5 -> target critic 1's [1, 2]
    atoms = m.shared_target_atoms(next_quantiles, taus)
    assert atoms.shape == (2, 1, 2)
    assert atoms.tolist() == [[[1.0, 3.0]], [[1.0, 2.0]]]
    # rows stay apart: a batch of two rows is each row's own answer
    torch.manual_seed(0)
    taus = torch.sort(torch.rand(2, 2, 4), -1).values
    taus[..., 0], taus[..., -1] = 0, 1
    quantiles = torch.randn(2, 2, 6)  # (C', B, C * N)
    both = m.shared_target_atoms(quantiles, taus)
    for b in range(2):
        torch.testing.assert_close(both[:, b:b + 1], m.shared_target_atoms(quantiles[:, b:b + 1], taus[:, b:b + 1]),
                                   rtol=0, atol=0)


@pytest.mark.parametrize("name", FQF_NAMES)
@pytest.mark.parametrize("target_fractions", ["shared", "next"])
def test_shared_target_is_read_at_the_predictions_fractions(name, target_fractions, tmp_path, monkeypatch):
    """Under `shared` every evaluation of the target critics reads, for online critic c, exactly c's
    tau_hat of (s, a), the fractions its prediction is trained at, bit for bit, for every target critic;
    under `next` (the check can fail) the target reads fractions of its own."""
    m = load_algo(name)
    calls, forward = [], m.ImplicitQuantileCritics.forward

    def recording(self, features, taus):
        params = list(self.parameters())
        kind = "frozen" if not params else ("online" if params[0].requires_grad else "target")
        calls.append((kind, taus.detach().clone()))
        return forward(self, features, taus)

    monkeypatch.setattr(m.ImplicitQuantileCritics, "forward", recording)
    steps, starts, critics, n, rows = 60, 50, 2, 5, 32
    train_in_process(m, dict(tiny_for(name), env="Pendulum-v1", total_timesteps=steps, learning_starts=starts,
                             eval_freq=steps, n_quantiles=n, target_fractions=target_fractions,
                             output_dir=str(tmp_path), run_name="run"))
    targets = [i for i, (kind, _) in enumerate(calls) if kind == "target"]
    assert len(targets) == steps - starts  # one target evaluation per update
    for i in targets:
        (kind, target_taus), (next_kind, predicted) = calls[i], calls[i + 1]
        assert next_kind == "online" and predicted.shape == (critics, rows, n)  # the prediction's tau_hat
        if target_fractions == "next":
            assert target_taus.shape == (critics, rows, n) and not torch.equal(target_taus, predicted)
            continue
        assert target_taus.shape == (critics, rows, critics * n)
        per_critic = target_taus.view(critics, rows, critics, n)  # [k, b, c]: target k at critic c's
        for k in range(critics):
            for c in range(critics):
                assert torch.equal(per_critic[k, :, c], predicted[c])
        assert not torch.equal(predicted[0], predicted[1])  # the critics' fractions differ: each its own
