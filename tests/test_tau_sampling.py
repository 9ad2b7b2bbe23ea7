"""IQN's --tau-sampling: the samplers (algos/utils/forced_fractions.py, once) draw what they say,
strictly inside (0, 1); per IQN script, its draws and its training use them."""

import json
import math

import pytest
import torch

from tests.conftest import load_algo, tiny_for, train_in_process
from utils.checks import UserError
from utils.forced_fractions import CLUSTER_JITTER, fraction_sampler, parse_tau_sampling

IQN = ["td3_iqn", "sac_iqn"]


@pytest.fixture(params=IQN, ids=IQN, scope="module")
def iqn(request):
    return load_algo(request.param)


def ks_statistic(samples: torch.Tensor, cdf) -> float:
    """sup_x |F_n(x) - F(x)| of the samples against a closed-form CDF."""
    x = samples.double().sort().values
    n = len(x)
    f = cdf(x)
    upper = torch.arange(1, n + 1, dtype=torch.float64) / n - f
    lower = f - torch.arange(n, dtype=torch.float64) / n
    return max(upper.max().item(), lower.max().item())


def test_uniform_is_the_default_draws():
    assert fraction_sampler("uniform", 1) is None


@pytest.mark.parametrize("a,b", [(0.3, 0.3), (5.0, 5.0), (2.0, 1.0)])
def test_beta_moments(a, b):
    torch.manual_seed(0)
    x = fraction_sampler(f"beta:{a:g},{b:g}", 1)((200_000,)).double()
    mean, var = a / (a + b), a * b / ((a + b) ** 2 * (a + b + 1))
    assert abs(x.mean().item() - mean) < 4 * math.sqrt(var / len(x))
    assert abs(x.var().item() / var - 1) < 0.02
    assert ((x > 0) & (x < 1)).all()


def test_beta_against_closed_form_cdfs():
    torch.manual_seed(0)
    n = 20_000
    critical = 1.63 / math.sqrt(n)  # Kolmogorov's 1 % critical value
    assert ks_statistic(fraction_sampler("beta:2,1", 1)((n,)), lambda x: x ** 2) < critical
    assert ks_statistic(fraction_sampler("beta:1,3", 1)((n,)), lambda x: 1 - (1 - x) ** 3) < critical
    assert ks_statistic(fraction_sampler("beta:1,1", 1)((n,)), lambda x: x) < critical


def test_beta_stays_strictly_inside():
    torch.manual_seed(0)
    x = fraction_sampler("beta:0.02,0.02", 1)((100_000,))  # most draws round to 0 or 1 in float32
    assert x.min().item() > 0 and x.max().item() < 1


def test_clustered_draws_near_k_fixed_centres():
    torch.manual_seed(0)
    x = fraction_sampler("clustered:3", 7)((30_000,))
    again = fraction_sampler("clustered:3", 7)((30_000,))
    other = fraction_sampler("clustered:3", 8)((30_000,))
    # the centres are drawn from the seed: the same seed, the same centres; another, others
    near = lambda values, c: (values - c).abs().min() <= CLUSTER_JITTER + 1e-6  # noqa: E731
    assert ((x > 0) & (x < 1)).all()
    groups = []
    for value in x.sort().values.tolist():
        if not groups or value - groups[-1][-1] > 2 * CLUSTER_JITTER:
            groups.append([])
        groups[-1].append(value)
    assert len(groups) <= 3 and all(max(g) - min(g) <= 2 * CLUSTER_JITTER + 1e-6 for g in groups)
    if len(groups) == 3:  # three separate clusters: each drawn a third of the time
        assert all(abs(len(g) / len(x) - 1 / 3) < 0.02 for g in groups)
    assert all(near(again, sum(g) / len(g)) for g in groups)
    assert not all(near(other, sum(g) / len(g)) for g in groups)


@pytest.mark.parametrize("scheme", ["pool", "per-row", "shared"])
def test_draw_fractions_uses_the_sampler(iqn, scheme):
    sampler = fraction_sampler("clustered:1", 3)
    taus, index = iqn.draw_fractions(scheme, 16, 5, 32, sampler=sampler)
    rows = iqn.row_fractions(taus, index)
    assert rows.shape[-1] == 5 and (rows.max() - rows.min()).item() <= 2 * CLUSTER_JITTER + 1e-6
    if scheme == "pool":
        assert taus.shape == (32,)


@pytest.mark.parametrize("text", ["gauss", "beta:0,1", "beta:1", "beta:a,b", "beta:inf,1", "clustered:0", "clustered:x",
                                  "uniform:3"])
def test_bad_tau_sampling(text):
    for flag in ["--tau-sampling", "--tau-sampling-target"]:
        with pytest.raises(UserError) as error:
            parse_tau_sampling(text, flag)
        assert str(error.value).startswith(("unknown " + flag + " ", flag + " beta:A,B")), str(error.value)


def test_tau_sampling_parses():
    assert parse_tau_sampling("uniform") == ("uniform", ())
    assert parse_tau_sampling("beta:0.3,2") == ("beta", (0.3, 2.0))
    assert parse_tau_sampling("clustered:3") == ("clustered", (3,))


@pytest.fixture
def sampler_draws(iqn, monkeypatch):
    """[(text, [fractions of each draw])], one entry per non-uniform sampler the run makes, in the
    order it makes them (training, then target): iqn.fraction_sampler, recording."""
    made = []
    real = fraction_sampler  # the script's own name for it is what it calls: that is the one replaced

    def recording(text, seed, device=None):
        sampler = real(text, seed, device)
        if sampler is None:
            return None
        draws = []
        made.append((text, draws))

        def draw(shape):
            draws.append(sampler(shape))
            return draws[-1]

        return draw

    monkeypatch.setattr(iqn, "fraction_sampler", recording)
    return made


def test_training_draws_its_fractions_from_the_sampler(iqn, sampler_draws, tmp_path):
    """The critic's training fractions come from --tau-sampling's sampler, the target's and the actor's
    stay uniform; config.json and the run name say so."""
    name = iqn.__name__.removeprefix("algos_")
    result = train_in_process(iqn, dict(tiny_for(name), env="Pendulum-v1", total_timesteps=80, eval_freq=80,
                                        learning_starts=50, output_dir=str(tmp_path), tau_sampling="beta:0.3,0.3"))
    updates = 80 - 50
    # once per critic update: the training fractions only
    assert [(text, len(draws)) for text, draws in sampler_draws] == [("beta:0.3,0.3", updates)]
    assert "__tau-beta0.3,0.3__" in result["run_dir"]
    with open(f"{result['run_dir']}/config.json") as f:
        config = json.load(f)
    assert config["tau_sampling"] == "beta:0.3,0.3" and config["tau_sampling_target"] == "uniform"


def test_forced_target_is_read_at_the_training_clusters(iqn, sampler_draws, tmp_path):
    """clustered:3 for both the training and the target fractions: the same 3 points (the centres come
    from --seed), so that the critic is read where it is trained."""
    name = iqn.__name__.removeprefix("algos_")
    train_in_process(iqn, dict(tiny_for(name), env="Pendulum-v1", total_timesteps=60, eval_freq=60, learning_starts=50,
                               output_dir=str(tmp_path), tau_sampling="clustered:3", tau_sampling_target="clustered:3"))
    train_taus, target_taus = (torch.cat([t.flatten() for t in draws]) for _, draws in sampler_draws)
    # each draw is a centre plus a jitter of at most CLUSTER_JITTER: with the same centres every
    # fraction of one lies within two jitters of some fraction of the other, both ways
    distance = (target_taus[:, None] - train_taus[None, :]).abs()
    assert distance.min(dim=1).values.max() <= 2 * CLUSTER_JITTER + 1e-6
    assert distance.min(dim=0).values.max() <= 2 * CLUSTER_JITTER + 1e-6
