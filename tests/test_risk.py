"""--risk: the distortions against hand values and closed forms and the staircase weights, once
(algos/utils/risk.py); per script, its Q_beta (QR's and FQF's risk_q_value against the closed form,
IQN's distorted estimate) and that --risk reaches its actor; the flags' errors, and a task where the
choice must differ."""

import csv
import math

import pytest
import torch

from tests.conftest import ALGOS, load_algo, tiny_for, train_in_process
from utils.checks import UserError
from utils.risk import distortion, distortion_inverse, staircase_weights
from utils.run import RunArgs, check_run_args

IQN_ALGOS = [name for name in ALGOS if name.endswith("_iqn")]
QR_ALGOS = [name for name in ALGOS if name.endswith("_qr")]
FQF_ALGOS = [name for name in ALGOS if name.endswith("_fqf")]
SETTINGS = [("cvar", 0.25), ("cvar", 1.0), ("wang", -0.75), ("wang", 0.75), ("cpw", 0.71), ("cpw", 0.3),
            ("power", -2.0), ("power", 2.0), ("power", 0.0)]

PHI = torch.distributions.Normal(0.0, 1.0)


@pytest.fixture(params=IQN_ALGOS, ids=IQN_ALGOS, scope="module")
def iqn_algo(request):
    return load_algo(request.param)


def grid(n=999, dtype=torch.float64):
    return torch.arange(1, n + 1, dtype=dtype) / (n + 1)


# ---------------------------------------------------------------------------------------------
# The distortions
# ---------------------------------------------------------------------------------------------

# beta(tau) worked out by hand (a calculator, not the code under test):
#   cvar 0.25 at 0.5: 0.125;  wang +-0.75 at 0.5: Phi(+-0.75) = 0.773373 / 0.226627;
#   power -2 at 0.5: 1 - 0.5^(1/3) = 0.206299;  power 2 at 0.5: 0.5^(1/3) = 0.793701;
#   cpw 0.71 at 0.1: 0.1^0.71 = 0.194984, 0.9^0.71 = 0.927923, (sum)^(1/0.71) = 1.177335 -> 0.165614
HAND = [("cvar", 0.25, 0.5, 0.125), ("wang", 0.75, 0.5, 0.773373), ("wang", -0.75, 0.5, 0.226627),
        ("power", -2.0, 0.5, 0.206299), ("power", 2.0, 0.5, 0.793701), ("cpw", 0.71, 0.1, 0.165614),
        ("cvar", 0.1, 0.9, 0.09), ("neutral", None, 0.3, 0.3)]


@pytest.mark.parametrize("risk,eta,tau,expected", HAND, ids=[f"{r}{e}@{t}" for r, e, t, _ in HAND])
def test_distortion_hand_values(risk, eta, tau, expected):
    value = distortion(torch.tensor([tau], dtype=torch.float64), risk, eta)
    assert value.item() == pytest.approx(expected, abs=2e-6)


@pytest.mark.parametrize("risk,eta", [("cvar", 1.0), ("wang", 0.0), ("power", 0.0), ("cpw", 1.0)])
def test_neutral_cases_are_the_identity(risk, eta):
    taus = grid()
    torch.testing.assert_close(distortion(taus, risk, eta), taus, rtol=0, atol=1e-12)


@pytest.mark.parametrize("risk,eta", SETTINGS)
def test_distortion_is_increasing_from_0_to_1(risk, eta):
    taus = torch.cat([torch.zeros(1, dtype=torch.float64), grid(), torch.ones(1, dtype=torch.float64)])
    beta = distortion(taus, risk, eta)
    assert beta[0].item() == pytest.approx(0.0, abs=1e-12)
    assert beta[-1].item() == pytest.approx(eta if risk == "cvar" else 1.0, abs=1e-12)
    assert (beta.diff() > 0).all()


@pytest.mark.parametrize("risk,eta", [s for s in SETTINGS if s[0] != "cvar"])
def test_inverse_inverts_the_distortion(risk, eta):
    taus = grid()
    torch.testing.assert_close(distortion_inverse(distortion(taus, risk, eta), risk, eta),
                               taus, rtol=0, atol=1e-9)
    # beta(G(u)) = u, less tightly: where beta is steep (cpw near 1), a bisection step of t moves beta far more
    torch.testing.assert_close(distortion(distortion_inverse(taus, risk, eta), risk, eta),
                               taus, rtol=0, atol=1e-6)


def test_cvar_inverse():
    # beta maps (0, 1) onto (0, eta): every u >= eta has G(u) = 1
    u = torch.tensor([0.0, 0.05, 0.125, 0.25, 0.5, 1.0], dtype=torch.float64)
    torch.testing.assert_close(distortion_inverse(u, "cvar", 0.25),
                               torch.tensor([0.0, 0.2, 0.5, 1.0, 1.0, 1.0], dtype=torch.float64))


@pytest.mark.parametrize("risk,eta", SETTINGS + [("neutral", None)])
def test_staircase_weights_are_probabilities(risk, eta):
    torch.manual_seed(0)
    inner = torch.rand(64, 9).sort(-1).values  # random staircases, 10 steps each, in float32
    taus = torch.cat([torch.zeros(64, 1), inner, torch.ones(64, 1)], dim=-1)
    weights = staircase_weights(taus, risk, eta)
    assert weights.shape == (64, 10)
    assert (weights >= 0).all()
    torch.testing.assert_close(weights.sum(-1), torch.ones(64), rtol=0, atol=1e-6)


def test_staircase_weights_by_hand():
    # CVaR_0.25 over the 4 steps of [0, 1/4, 1/2, 3/4, 1]: all weight on the first step; over 8 steps, 1/2 each
    # on the first two; Wang -0.75 over 2 steps: G(1/2) = Phi(0.75) = 0.773373 on the lower one
    quarter = torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0])
    torch.testing.assert_close(staircase_weights(quarter, "cvar", 0.25), torch.tensor([1.0, 0.0, 0.0, 0.0]))
    eighth = torch.arange(9) / 8
    torch.testing.assert_close(staircase_weights(eighth, "cvar", 0.25), torch.tensor([0.5, 0.5, 0, 0, 0, 0, 0, 0.0]))
    half = torch.tensor([0.0, 0.5, 1.0])
    torch.testing.assert_close(staircase_weights(half, "wang", -0.75), torch.tensor([0.773373, 0.226627]), atol=1e-6, rtol=0)


def normal_cvar(alpha):
    """CVaR_alpha of N(0, 1), the mean of its lower alpha tail: -phi(Phi^-1(alpha)) / alpha."""
    z = PHI.icdf(torch.tensor(alpha, dtype=torch.float64))
    return -(torch.exp(-z ** 2 / 2) / math.sqrt(2 * math.pi)).item() / alpha


@pytest.mark.parametrize("name", QR_ALGOS)
def test_qr_q_beta_of_a_known_distribution(name):
    """Q_beta of the staircase at N fixed fractions, for N(0, 1): CVaR_0.25 = -1.2711 and Wang's
    distorted mean (Phi^-1(beta(U)) = Phi^-1(U) + eta: the mean is eta), within an error that shrinks with N."""
    algo = load_algo(name)
    errors = {}
    for n in (10, 100, 1000):
        quantiles = PHI.icdf(algo.fixed_fractions(n).double())  # the true quantiles at tau_hat_i
        edges = torch.arange(n + 1, dtype=torch.float64) / n
        for risk, eta, exact in [("cvar", 0.25, normal_cvar(0.25)), ("wang", -0.75, -0.75), ("power", -2.0, None)]:
            q = algo.risk_q_value(quantiles.expand(1, 1, n), staircase_weights(edges, risk, eta)).item()
            if exact is not None:
                errors.setdefault(risk, []).append(abs(q - exact))
    for risk, errs in errors.items():
        assert errs[0] > errs[1] > errs[2], (risk, errs)
        assert errs[2] < 2e-3, (risk, errs)
    # neutral: the mean of the quantiles, Q itself
    q = torch.randn(2, 3, 7)
    assert torch.equal(algo.risk_q_value(q, None), q.mean(-1))


@pytest.mark.parametrize("name", FQF_ALGOS)
def test_fqf_q_beta_at_unequal_fractions(name):
    """FQF's Q_beta at proposed (unequal) fractions, quantile values at the midpoints, tends to CVaR_0.25
    of N(0, 1) as the steps shrink; neutral is fqf_q_value exactly."""
    algo = load_algo(name)
    exact = normal_cvar(0.25)
    errors = []
    for n in (20, 200, 2000):
        u = (torch.arange(n + 1, dtype=torch.float64) / n)
        taus = u ** 1.5  # finer steps near 0: unequal fractions from 0 to 1
        quantiles = PHI.icdf(algo.midpoint_fractions(taus))
        errors.append(abs(algo.risk_q_value(taus, quantiles, "cvar", 0.25).item() - exact))
    assert errors[0] > errors[1] > errors[2] and errors[2] < 2e-3, errors
    taus = torch.tensor([[0.0, 0.1, 0.5, 0.6, 1.0]])
    quantiles = torch.randn(1, 4)
    assert torch.equal(algo.risk_q_value(taus, quantiles, "neutral", None), algo.fqf_q_value(taus, quantiles))


@pytest.mark.parametrize("scheme", ["pool", "per-row", "shared"])
@pytest.mark.parametrize("risk,eta", [("cvar", 0.25), ("wang", -0.75)])
def test_iqn_distorted_estimate_is_unbiased(iqn_algo, scheme, risk, eta):
    """The mean over the actor's K fractions of F^-1(beta(tau)), tau drawn as the script draws them,
    estimates Q_beta without bias: for N(0, 1) CVaR_0.25 = -1.2711, Wang -0.75 gives -0.75."""
    torch.manual_seed(1)
    exact = normal_cvar(0.25) if risk == "cvar" else eta
    estimates = []
    for _ in range(400):
        taus, index = iqn_algo.draw_fractions(scheme, 64, 8, 128)
        distorted = iqn_algo.row_fractions(distortion(taus, risk, eta), index).double()
        estimates.append(PHI.icdf(distorted).expand(64, 8).mean(-1))  # (64,) per-row estimates of Q_beta
    batch_means = torch.stack([e.mean() for e in estimates])  # the draws of different passes are independent
    mean, stderr = batch_means.mean().item(), batch_means.std().item() / math.sqrt(len(batch_means))
    assert abs(mean - exact) < 4 * stderr + 1e-3, (mean, exact, stderr)


# ---------------------------------------------------------------------------------------------
# The flags
# ---------------------------------------------------------------------------------------------

BAD_RISK = {
    "unknown-risk": (["--risk", "optimistic"], "risk"),
    "cvar-zero": (["--risk", "cvar", "--risk-param", "0"], "(0, 1]"),
    "cvar-above-one": (["--risk", "cvar", "--risk-param", "1.5"], "(0, 1]"),
    "cpw-not-monotone": (["--risk", "cpw", "--risk-param", "0.2"], "0.28"),
    "nan": (["--risk", "wang", "--risk-param", "nan"], "finite"),
    "param-without-risk": (["--risk-param", "0.5"], "--risk"),
}


@pytest.mark.parametrize("case", BAD_RISK, ids=list(BAD_RISK))
def test_bad_risk_flags(case):
    flags, named = BAD_RISK[case]
    values = dict(zip((f.removeprefix("--").replace("-", "_") for f in flags[::2]), flags[1::2]))
    if "risk_param" in values:
        values["risk_param"] = float(values["risk_param"])
    with pytest.raises(UserError) as error:
        check_run_args(RunArgs(**values))
    assert named in str(error.value), str(error.value)


def test_bad_risk_is_one_line(run_script_argv, assert_error_exit, tmp_path):
    # from the command line, where tyro could have answered with a box: one line of ours
    from tests.conftest import cli_flags

    base = cli_flags(**dict(tiny_for("sac_qr"), env="Pendulum-v1", total_timesteps=60, eval_freq=60, output_dir=str(tmp_path)))
    line = assert_error_exit(run_script_argv("sac_qr", *base, "--risk", "optimistic"), code=2)
    assert "--risk 'optimistic'" in line and "cvar" in line, line
    assert not any(tmp_path.iterdir()), "a rejected run must not leave a run folder"


def test_risk_reaches_the_actor(algo, tiny_args, tmp_path):
    """--risk changes the actor's objective and nothing before its first update: from one seed, a neutral
    and a CVaR run have the same critic after one update, and different actors after a few."""
    def model(risk, total):
        run_name = f"{risk}{total}"
        train_in_process(algo, dict(tiny_args, env="Pendulum-v1", total_timesteps=total, eval_freq=total,
                                    learning_starts=50, output_dir=str(tmp_path), run_name=run_name, risk=risk))
        return torch.load(tmp_path / run_name / "model.pt", weights_only=True)

    neutral, cvar = model("neutral", 51), model("cvar", 51)  # one update: the critic's comes first
    for key, value in neutral["critic"].items():
        assert torch.equal(cvar["critic"][key], value), key
    neutral, cvar = model("neutral", 56), model("cvar", 56)
    assert any(not torch.equal(cvar["actor"][key], value) for key, value in neutral["actor"].items())


# ---------------------------------------------------------------------------------------------
# The task, and the behaviour
# ---------------------------------------------------------------------------------------------


def test_risky_task_rewards():
    """RiskyChoice-v0: x = 0 pays 1 always; x = 1 pays 2 or -3, the loss with frequency 0.1."""
    import gymnasium as gym
    import numpy as np

    from tasks import risky

    env = gym.make("tasks.risky:RiskyChoice-v0")
    env.reset(seed=0)
    for _ in range(10):
        env.reset()
        assert env.step(np.array([-1.0]))[1] == 1.0
    rewards = []
    for _ in range(20000):
        env.reset()
        _, reward, terminated, truncated, info = env.step(np.array([1.0]))
        assert terminated and not truncated and info["risky_share"] == 1.0
        rewards.append(reward)
    rewards = np.array(rewards)
    assert set(np.unique(rewards)) == {2.0, -3.0}
    assert abs((rewards < 0).mean() - risky.P_LOSS) < 4 * math.sqrt(0.1 * 0.9 / len(rewards))
    env.reset()
    _, half, *_ = env.step(np.array([0.0]))  # x = 1/2
    assert half in (1.5, -1.0)


def final_risky_share(algo, run_dir):
    """x of a RiskyChoice run's final deterministic action (its model.pt)."""
    model = torch.load(run_dir / "model.pt", map_location="cpu", weights_only=True)
    actor = algo.Actor(model["obs_dim"], model["act_dim"], model["hidden_dim"])
    actor.load_state_dict(model["actor"])
    with torch.no_grad():
        return (actor.act(torch.ones(1, 1)).item() + 1) / 2


def test_neutral_takes_the_risky_way_and_cvar_the_safe_one(risky_runs, tmp_path):
    """On RiskyChoice-v0 the mean favours the risky way (+0.5 per unit of x) and CVaR_0.25 the safe
    one (-1.0): a brief sac_qr run of each (conftest's risky_runs) must end on its own side."""
    algo = load_algo("sac_qr")
    neutral = final_risky_share(algo, risky_runs["neutral"])
    cvar = final_risky_share(algo, risky_runs["cvar"])
    assert neutral > 0.6 and cvar < 0.4, (neutral, cvar)
    # bench/experiments/risk_choice.py reads the same choices from the run folders
    from tests.conftest import load_bench

    assert load_bench("experiments.risk_choice").main([str(risky_runs["root"]), "--out", str(tmp_path)]) == 0
    rows = {row["setting"]: row for row in csv.DictReader(open(tmp_path / "risk_choice.csv"))}
    shares = {setting: float(row["risky_share"]) for setting, row in rows.items()}
    assert shares == {"neutral": pytest.approx(neutral, abs=1e-4), "cvar 0.25": pytest.approx(cvar, abs=1e-4)}
    # and the critics' own ranking: the neutral critic values the risky way more, the CVaR one the safe way
    # (true values: Q 1 against 1.5; CVaR_0.25 1 against 0); pre-tanh is atanh(2x - 1)
    value = {setting: (float(row["critic_q_safe"]), float(row["critic_q_risky"])) for setting, row in rows.items()}
    assert value["neutral"][1] > value["neutral"][0] and value["cvar 0.25"][0] > value["cvar 0.25"][1], value
    assert float(rows["neutral"]["pre_tanh"]) == pytest.approx(math.atanh(2 * neutral - 1), abs=2e-3)
    assert "| neutral | sac_qr |" in (tmp_path / "risk_choice.md").read_text()
    assert (tmp_path / "risk_choice.png").stat().st_size > 1000
