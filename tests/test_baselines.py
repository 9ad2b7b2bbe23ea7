"""The expected-value baselines, algos/td3.py and algos/sac.py (issue 25), per script: the target and
the loss against hand-computed values, the command line (--help, the refused distributional flags,
bad input), the same seed giving the same run, a resumed run that is the run that never stopped,
calibration's one-atom distribution, and learning Pendulum. The machinery they share with the six
is tested once (tests/test_run.py, tests/test_checkpoint.py, ...)."""

import dataclasses
import math
import os
import sys

import pytest
import torch

from tests.conftest import TINY, interrupted_run, load_algo, read_rows, save_as_from_cuda, train_in_process
from utils.run import RunArgs

BASELINES = ["td3", "sac"]
SIBLING = {"td3": "td3_qr", "sac": "sac_qr"}
TINY_BASELINE = {key: value for key, value in TINY.items() if key != "n_quantiles"}


@pytest.fixture(params=BASELINES, scope="module")
def baseline(request):
    return load_algo(request.param)


def name_of(module):
    return module.__name__.removeprefix("algos_")



def test_exposes_the_names_of_its_siblings(baseline):
    sibling = load_algo(SIBLING[name_of(baseline)])
    assert issubclass(baseline.Args, RunArgs)
    for name in ["Args", "check_args", "train", "Actor", "Critics", "bellman_target", "mse_loss",
                 "critic_distribution", "target_policy", "to_env_action"]:
        assert hasattr(baseline, name), name
    # the same flags as its distributional sibling but the quantiles' and --kappa
    fields = {f.name for f in dataclasses.fields(baseline.Args)}
    assert fields == {f.name for f in dataclasses.fields(sibling.Args)} - {"n_quantiles", "kappa"}


def test_sac_target_and_loss_by_hand():
    m = load_algo("sac")
    rewards, terminated = torch.tensor([1.0, -2.0]), torch.tensor([0.0, 1.0])
    next_q = torch.tensor([[3.0, 5.0], [4.0, 1.0]])  # (C=2, B=2): the lower per sample: 3, 1
    next_log_prob, alpha, gamma = torch.tensor([-1.0, 2.0]), 0.5, 0.9
    target = m.bellman_target(rewards, terminated, next_q, next_log_prob, alpha, gamma)
    # y_0 = 1 + 0.9 * (3 + 0.5), y_1 = -2 (terminated)
    assert torch.allclose(target, torch.tensor([1 + 0.9 * 3.5, -2.0]))
    q = torch.tensor([[4.0, -1.0], [5.0, -3.0]], requires_grad=True)
    loss = m.mse_loss(q, target)
    # 0.5 * (mean((4 - 4.15)^2, (-1 + 2)^2) + mean((5 - 4.15)^2, (-3 + 2)^2))
    expected = 0.5 * (((4 - 4.15) ** 2 + 1) / 2 + ((5 - 4.15) ** 2 + 1) / 2)
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    loss.backward()
    assert torch.allclose(q.grad, (q.detach() - target) / 2)  # 0.5 * 2 (Q - y) / B
    assert target.grad is None


def test_td3_target_and_loss_by_hand():
    m = load_algo("td3")
    rewards, terminated = torch.tensor([1.0, -2.0]), torch.tensor([0.0, 1.0])
    next_q = torch.tensor([[3.0, 5.0], [4.0, 1.0]])
    target = m.bellman_target(rewards, terminated, next_q, 0.9)
    assert torch.allclose(target, torch.tensor([1 + 0.9 * 3.0, -2.0]))
    q = torch.tensor([[4.0, -1.0], [5.0, -3.0]], requires_grad=True)
    loss = m.mse_loss(q, target)
    assert loss.item() == pytest.approx(((4 - 3.7) ** 2 + 1) / 2 + ((5 - 3.7) ** 2 + 1) / 2, rel=1e-6)
    loss.backward()
    assert torch.allclose(q.grad, q.detach() - target)  # 2 (Q - y) / B, B = 2


def test_help_and_the_refused_flags(baseline, run_script_argv, assert_error_exit, tmp_path, monkeypatch, capsys):
    """--help and one refused flag from the command line (a process each); the other refusals through
    the same utils.run.main in this process (sys.argv as the command line gives it): one error line each."""
    from utils import run as run_module

    name = name_of(baseline)
    proc = run_script_argv(name, "--help")
    assert proc.returncode == 0 and "--learning-rate" in proc.stdout and "--n-quantiles" not in proc.stdout
    proc = run_script_argv(name, "--env", "Pendulum-v1", "--output-dir", str(tmp_path), "--n-quantiles", "7")
    assert "--n-quantiles" in assert_error_exit(proc, code=2)
    for argv, named in [(["--kappa=2"], "--kappa"), (["--risk", "cvar"], "--risk"), (["--gamma", "1.5"], "--gamma"),
                        (["--batch-size", "0"], "--batch-size")]:
        monkeypatch.setattr(sys, "argv", [f"{name}.py", "--env", "Pendulum-v1", "--output-dir", str(tmp_path), *argv])
        with pytest.raises(SystemExit) as exit_:
            run_module.main(baseline.train, baseline.Args)
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and err.startswith("error: ") and err.count("\n") == 1 and named in err, err
    assert not any(tmp_path.iterdir()), "a refused run leaves no folder"


def test_same_seed_same_run_and_calibration_one_atom(baseline, tmp_path):
    args = dict(TINY_BASELINE, env="Pendulum-v1", total_timesteps=300, learning_starts=100, eval_freq=150,
                calibration_episodes=2, output_dir=str(tmp_path))
    for run_name in ("a", "b"):
        train_in_process(baseline, dict(args, run_name=run_name))
    assert read_rows(tmp_path / "a" / "eval.csv")[0][:3] == read_rows(tmp_path / "b" / "eval.csv")[0][:3]
    assert read_rows(tmp_path / "a" / "calibration.csv") == read_rows(tmp_path / "b" / "calibration.csv")
    models = [torch.load(tmp_path / d / "model.pt", weights_only=True) for d in "ab"]
    for key, value in models[0]["critic"].items():
        assert torch.equal(models[1]["critic"][key], value), key
    assert "n_quantiles" not in models[0]
    # calibration: the lower critic's Q as one atom, so W1 = mean_k |Q - G_k| >= |Q - mean_k G_k| = |mean_error|
    for row in read_rows(tmp_path / "a" / "calibration.csv"):
        step, w1, mean_error, predicted_q, return_mean = int(row[0]), *map(float, row[1:5])
        assert w1 >= abs(mean_error) - 1e-3 and mean_error == pytest.approx(predicted_q - return_mean, abs=2e-4)


def test_critic_distribution_is_the_lower_q(baseline):
    critic = baseline.Critics(3, 1, 8, 2)
    obs, action = torch.randn(3), torch.rand(1)
    atoms, weights, q = baseline.critic_distribution(critic, obs, action)
    with torch.no_grad():
        both = critic(obs.unsqueeze(0), action.unsqueeze(0))[:, 0]
    assert list(weights) == [1.0] and atoms[0] == pytest.approx(q) and q == pytest.approx(float(both.min()))


def test_resumed_run_is_the_run_that_never_stopped(baseline, tmp_path):
    """As tests/test_resume.py for the six: on the deterministic Line-v0, stopped after its checkpoint at
    step 100 (an episode boundary) and resumed from it saved as a GPU run saves it."""
    args = dict(TINY_BASELINE, env="tests.line_env:Line-v0", total_timesteps=200, eval_freq=50,
                checkpoint_freq=100, log_freq=25, cuda=False, output_dir=str(tmp_path))
    train_in_process(baseline, dict(args, run_name="whole"))
    stopped = interrupted_run(baseline, dict(args, run_name="stopped"), evaluations_after=1)
    ckpt_path = os.path.join(stopped, "checkpoint.pt")
    save_as_from_cuda(torch.load(ckpt_path, weights_only=True), ckpt_path)
    train_in_process(baseline, dict(args, run_name="stopped", resume=True))
    whole, resumed = read_rows(tmp_path / "whole" / "eval.csv"), read_rows(tmp_path / "stopped" / "eval.csv")
    assert [row[:3] for row in resumed] == [row[:3] for row in whole] and len(whole) == 4
    models = [torch.load(tmp_path / d / "model.pt", weights_only=True) for d in ("whole", "stopped")]
    for net in ("actor", "critic"):
        for key, value in models[0][net].items():
            assert torch.equal(models[1][net][key], value), (net, key)


@pytest.mark.parametrize("name", BASELINES)
def test_learns_pendulum(name, tmp_path):
    """6000 steps (1000 random): the swing-up is learned, from about -1200 to -1500 (random) to above
    -400 (seed 1 on this project's 2-core machine: sac -241.0, td3 -211.0 at step 6000)."""
    m = load_algo(name)
    train_in_process(m, dict(TINY_BASELINE, env="Pendulum-v1", total_timesteps=6000, learning_starts=1000,
                             hidden_dim=64, batch_size=64, eval_freq=6000, eval_episodes=3, seed=1,
                             output_dir=str(tmp_path), run_name="learn"))
    returns = [float(row[1]) for row in read_rows(tmp_path / "learn" / "eval.csv")]
    assert math.isfinite(returns[-1]) and returns[-1] > -400, returns
