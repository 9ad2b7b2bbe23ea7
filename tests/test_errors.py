"""Bad input and a non-finite loss, per script: a mistake in a method flag is one `error:` line and
exit status 2 from the command line, with no run folder; every method flag's own check; a run whose
losses turn NaN stops at that step, keeping what it wrote; a NaN action stops the run before the
environment sees it.

The flags every script shares (utils.run.RunArgs), the tasks make_env refuses, the output folder and
main()'s exit statuses are the machinery's: tests/test_run.py tests them once.
"""

import json
import re

import pytest

from tests import nan_env
from tests.conftest import cli_flags, main_in_process, tiny_for, train_in_process

# (field, bad value, what the message names) for every method flag a script may have: a script is
# checked on those of its Args' fields that are here
METHOD_FLAGS = [
    ("n_quantiles", 0, "--n-quantiles must be at least 1"),
    ("buffer_size", 0, "--buffer-size must be at least 1"),
    ("batch_size", 0, "--batch-size must be at least 1"),
    ("hidden_dim", 0, "--hidden-dim must be at least 1"),
    ("n_critics", 0, "--n-critics must be at least 1"),
    ("learning_starts", -1, "--learning-starts must not be negative"),
    ("learning_rate", 0.0, "--learning-rate must be positive"),
    ("learning_rate", float("nan"), "--learning-rate must be positive"),
    ("kappa", 0.0, "--kappa must be positive"),
    ("gamma", 1.5, "--gamma must lie in [0, 1]"),
    ("gamma", -0.1, "--gamma must lie in [0, 1]"),
    ("tau", 0.0, "--tau must lie in (0, 1]"),
    ("tau", 1.5, "--tau must lie in (0, 1]"),
    # TD3
    ("policy_delay", 0, "--policy-delay must be at least 1"),
    ("exploration_noise", -0.1, "--exploration-noise must not be negative"),
    ("policy_noise", -0.1, "--policy-noise must not be negative"),
    ("noise_clip", -0.1, "--noise-clip must not be negative"),
    # SAC
    ("alpha", -0.1, "--alpha must not be negative"),
    # IQN and FQF
    ("embedding_dim", 0, "--embedding-dim must be at least 1"),
    ("n_cosines", 0, "--n-cosines must be at least 1"),
    ("merge_hidden_dim", -1, "--merge-hidden-dim must not be negative"),
    # IQN
    ("fraction_pool", 0, "--fraction-pool must be at least 1"),
    ("n_target_quantiles", -1, "--n-target-quantiles must not be negative"),
    ("n_policy_quantiles", -1, "--n-policy-quantiles must not be negative"),
    ("tau_sampling", "gauss", "--tau-sampling"),
    ("tau_sampling_target", "beta:0,1", "--tau-sampling-target"),
    # FQF
    ("fpn_learning_rate", 0.0, "--fpn-learning-rate must be positive"),
    ("entropy_coef", -0.1, "--entropy-coef must not be negative"),
]
# the fields each script must check: its family's (a flag that lost its check fails the test below)
EXPECTED = {
    "all": {"n_quantiles", "buffer_size", "batch_size", "hidden_dim", "n_critics", "learning_starts",
            "learning_rate", "kappa", "gamma", "tau"},
    "td3": {"policy_delay", "exploration_noise", "policy_noise", "noise_clip"},
    "sac": {"alpha"},
    "qr": set(),
    "iqn": {"embedding_dim", "n_cosines", "merge_hidden_dim", "fraction_pool", "n_target_quantiles", "n_policy_quantiles",
            "tau_sampling", "tau_sampling_target"},
    "fqf": {"embedding_dim", "n_cosines", "merge_hidden_dim", "fpn_learning_rate", "entropy_coef"},
}


def test_every_method_flag_is_checked(algo, tiny_args):
    """check_args rejects each bad method flag with a UserError that names it; the defaults pass."""
    from utils.checks import UserError

    name = algo.__name__.removeprefix("algos_")
    fields = set(algo.Args.__dataclass_fields__)
    expected = EXPECTED["all"] | EXPECTED[name[:3]] | EXPECTED[name[4:]]
    assert expected <= fields, expected - fields
    algo.check_args(algo.Args(**tiny_args))
    problems = []
    for field, value, message in METHOD_FLAGS:
        if field not in fields:
            continue
        try:
            algo.check_args(algo.Args(**dict(tiny_args, **{field: value})))
            problems.append(f"{field}={value}: accepted")
        except UserError as e:
            if message not in str(e):
                problems.append(f"{field}={value}: {e}")
    assert not problems, problems


def test_bad_method_flag_is_one_error_line(algo, tiny_args, run_script, assert_error_exit, tmp_path):
    """Exit status 2, one `error:` line naming the flag, no traceback, no run folder: from the command
    line for sac_qr (a process), through the same main() in this process for the others."""
    args = dict(tiny_args, env="Pendulum-v1", total_timesteps=60, eval_freq=60, output_dir=str(tmp_path), n_quantiles=0)
    name = algo.__name__.removeprefix("algos_")
    proc = run_script(algo, **args) if name == "sac_qr" else main_in_process(name, cli_flags(**args))
    line = assert_error_exit(proc, code=2)
    assert "--n-quantiles must be at least 1" in line, line
    assert not any(tmp_path.iterdir()), "a rejected run must not leave a run folder"


def test_non_finite_loss_stops_the_run(algo, tiny_args, tmp_path, read_eval_csv):
    """The script records its losses in the non-finite flag: the run stops soon after the rewards turn
    NaN, naming the step, with the evaluations before it written and model.pt saved at them."""
    total, eval_freq = 400, 50
    with pytest.raises(FloatingPointError, match=r"^non-finite loss at step \d+$") as error:
        train_in_process(algo, dict(tiny_args, env="tests.nan_env:NanReward-v0", total_timesteps=total,
                                    eval_freq=eval_freq, output_dir=str(tmp_path), run_name="nan"))
    step = int(re.search(r"step (\d+)", str(error.value)).group(1))
    # rewards turn NaN after NAN_AFTER steps; a NaN transition is in a batch of 32 a few steps later
    assert nan_env.NAN_AFTER < step < nan_env.NAN_AFTER + 50, step
    run_dir = tmp_path / "nan"
    with open(run_dir / "config.json") as f:
        assert json.load(f)["env"] == "tests.nan_env:NanReward-v0"
    header, rows = read_eval_csv(run_dir / "eval.csv")
    assert header[:3] == ["step", "mean_return", "std_return"]
    assert [int(row[0]) for row in rows] == list(range(eval_freq, step, eval_freq))  # the evaluations before it
    assert (run_dir / "model.pt").is_file()  # saved at those evaluations
    assert not (run_dir / "summary.json").exists()


def test_non_finite_action_stops_the_run_before_the_environment_sees_it(algo, tiny_args, tmp_path):
    """A NaN action while every loss is finite (here the actor's, after a NaN observation) stops the
    run at its step; NanObservation-v0 asserts on it as pybullet does, a traceback without the check.
    After a non-finite loss the run names the loss (test_non_finite_loss_stops_the_run)."""
    at = nan_env.NAN_OBSERVATION_AT
    with pytest.raises(FloatingPointError, match=rf"^non-finite action at step {at + 1}$"):
        # the first update would come after the action at step at + 1: no loss has seen the NaN
        train_in_process(algo, dict(tiny_args, env="tests.nan_env:NanObservation-v0", total_timesteps=2 * at,
                                    learning_starts=at, eval_freq=2 * at, output_dir=str(tmp_path), run_name="nan"))
    assert not (tmp_path / "nan" / "summary.json").exists()


def test_non_finite_loss_is_exit_status_1(run_script, assert_error_exit, tmp_path):
    """The same from the command line (one script: main() turns it into the status): one line, status 1."""
    proc = run_script("sac_qr", **dict(tiny_for("sac_qr"), env="tests.nan_env:NanReward-v0", total_timesteps=400,
                                       eval_freq=50, output_dir=str(tmp_path), run_name="nan"))
    line = assert_error_exit(proc, code=1)
    assert re.fullmatch(r"error: non-finite loss at step \d+; the outputs written so far are kept", line), line
