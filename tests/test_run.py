"""The run machinery, once (algos/utils/run.py, checks.py, envs.py, naming.py): the flags every script
shares, main()'s exit statuses, the run folder and its name, the tasks make_env refuses, a finished
run's --resume. Each script's own flags and its command line: tests/test_errors.py, test_end_to_end.py.
"""

import json
import math
import sys
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest
import torch

from tests.conftest import cli_flags, load_algo, tiny_for, train_in_process
from utils import checks
from utils.checks import UserError
from utils.envs import evaluate, make_env, to_env_action
from utils.naming import run_name, setting_label, setting_parts
from utils.run import NonFiniteFlag, Run, RunArgs, after_event_files, check_run_args, main

# ---------------------------------------------------------------------------------------------
# RunArgs' checks
# ---------------------------------------------------------------------------------------------

BAD_RUN_ARGS = {
    "total-timesteps-zero": (dict(total_timesteps=0), "--total-timesteps must be at least 1"),
    "eval-freq-zero": (dict(eval_freq=0), "--eval-freq must be at least 1"),
    "eval-episodes-zero": (dict(eval_episodes=0), "--eval-episodes must be at least 1"),
    "log-freq-zero": (dict(log_freq=0), "--log-freq must be at least 1"),
    "checkpoint-freq-zero": (dict(checkpoint_freq=0), "--checkpoint-freq must be at least 1"),
    "video-freq-zero": (dict(video_freq=0), "--video-freq must be at least 1"),
    "negative-threads": (dict(threads=-1), "--threads must not be negative"),
    "negative-calibration-episodes": (dict(calibration_episodes=-1), "--calibration-episodes must not be negative"),
    "resume-without-run-name": (dict(resume=True), "--resume needs --run-name"),
}


@pytest.mark.parametrize("case", BAD_RUN_ARGS, ids=list(BAD_RUN_ARGS))
def test_bad_run_flags(case):
    values, message = BAD_RUN_ARGS[case]
    with pytest.raises(UserError) as error:
        check_run_args(RunArgs(**values))
    assert message in str(error.value), str(error.value)


def test_default_run_flags_pass():
    check_run_args(RunArgs())
    check_run_args(RunArgs(resume=True, run_name="r", threads=2, calibration_episodes=0))


def test_track_without_wandb_is_a_user_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # importing it raises ImportError
    with pytest.raises(UserError, match="requirements-track.txt"):
        check_run_args(RunArgs(track=True))


@dataclass
class Flags:
    count: int = 1
    scale: float = 1.0
    gamma: float = 0.99
    tau: float = 0.005


@pytest.mark.parametrize("check,values,message", [
    (lambda a: checks.at_least_one(a, "count"), dict(count=0), "--count must be at least 1, got 0"),
    (lambda a: checks.not_negative(a, "scale"), dict(scale=-0.5), "--scale must not be negative, got -0.5"),
    (lambda a: checks.not_negative(a, "scale"), dict(scale=math.nan), "--scale must not be negative, got nan"),
    (lambda a: checks.positive(a, "scale"), dict(scale=0.0), "--scale must be positive, got 0.0"),
    (lambda a: checks.positive(a, "scale"), dict(scale=math.nan), "--scale must be positive, got nan"),
    (lambda a: checks.finite_not_negative(a, "scale"), dict(scale=math.inf), "--scale must be a finite number >= 0, got inf"),
    (lambda a: checks.check_discount(a), dict(gamma=1.5), "--gamma must lie in [0, 1], got 1.5"),
    (lambda a: checks.check_discount(a), dict(gamma=-0.1), "--gamma must lie in [0, 1], got -0.1"),
    (lambda a: checks.check_discount(a), dict(tau=0.0), "--tau must lie in (0, 1], got 0.0"),
    (lambda a: checks.check_discount(a), dict(tau=1.5), "--tau must lie in (0, 1], got 1.5"),
], ids=["at-least-one", "not-negative", "not-negative-nan", "positive", "positive-nan", "finite", "gamma-above",
        "gamma-below", "tau-zero", "tau-above"])
def test_flag_checks(check, values, message):
    check(Flags())  # the defaults pass
    with pytest.raises(UserError) as error:
        check(Flags(**values))
    assert str(error.value) == message
    # the edges that are allowed
    checks.check_discount(Flags(gamma=0.0, tau=1.0))
    checks.check_discount(Flags(gamma=1.0))


# ---------------------------------------------------------------------------------------------
# main(): the exit statuses
# ---------------------------------------------------------------------------------------------


def run_main(monkeypatch, train, *argv):
    """main(train, RunArgs) with these flags -> its exit status (0 when it returns)."""
    monkeypatch.setattr(sys, "argv", ["script.py", *argv])
    code = 0
    try:
        main(train, RunArgs)
    except SystemExit as e:
        code = e.code
    return code


def raising(error):
    def train(args):
        raise error
    return train


def test_main_exit_statuses(monkeypatch, capsys):
    seen = []

    def finished(args):
        seen.append(args)
        return {"final_mean_return": 12.3456, "final_std_return": 0.5, "run_dir": "runs/x"}

    assert run_main(monkeypatch, finished, "--env", "Pendulum-v1", "--seed", "7") == 0
    assert seen[0].env == "Pendulum-v1" and seen[0].seed == 7  # the flags reach train as RunArgs
    out, err = capsys.readouterr()
    assert out == "final evaluation: 12.35 +- 0.50; outputs in runs/x\n" and err == ""

    assert run_main(monkeypatch, raising(UserError("--foo is wrong"))) == 2
    assert capsys.readouterr().err == "error: --foo is wrong\n"  # one line, no traceback

    assert run_main(monkeypatch, raising(FloatingPointError("non-finite loss at step 7"))) == 1
    assert capsys.readouterr().err == "error: non-finite loss at step 7; the outputs written so far are kept\n"

    assert run_main(monkeypatch, raising(KeyboardInterrupt())) == 130
    err = capsys.readouterr().err
    assert err.startswith("interrupted: the outputs written so far are kept") and err.count("\n") == 1

    with pytest.raises(RuntimeError, match="a bug"):  # anything else is a bug: its traceback is shown
        run_main(monkeypatch, raising(RuntimeError("a bug")))


def test_main_help_and_a_malformed_flag(monkeypatch, capsys):
    assert run_main(monkeypatch, raising(AssertionError("not trained")), "--help") == 0
    assert "--total-timesteps" in capsys.readouterr().out
    assert run_main(monkeypatch, raising(AssertionError("not trained")), "--seed", "one") == 2  # tyro's own message


# ---------------------------------------------------------------------------------------------
# The run folder and its name
# ---------------------------------------------------------------------------------------------


def test_run_name_and_setting_label():
    config = dict(env="tasks.risky:RiskyChoice/v0", n_quantiles=7, seed=2, reward_noise=1.0, action_noise=0.0,
                  sticky_actions=0.25, obs_noise=0.05, tau_sampling="beta:0.3,0.3", risk="cvar", risk_param=0.25)
    assert setting_parts(config) == ["rnoise1", "sticky0.25", "onoise0.05", "tau-beta0.3,0.3", "cvar0.25"]
    assert setting_label(config) == "rnoise1__sticky0.25__onoise0.05__tau-beta0.3,0.3__cvar0.25"
    assert run_name(config, "sac_iqn", 1234) == \
        "tasks.risky_RiskyChoice_v0__sac_iqn__N7__s2__rnoise1__sticky0.25__onoise0.05__tau-beta0.3,0.3__cvar0.25__1234"
    plain = dict(env="Pendulum-v1", n_quantiles=5, seed=3, risk="neutral", risk_param=None, tau_sampling="uniform")
    assert setting_label(plain) == "" and run_name(plain, "td3_qr", 9) == "Pendulum-v1__td3_qr__N5__s3__9"
    assert run_name(dict(env="Pendulum-v1", seed=1), "sac", 9) == "Pendulum-v1__sac__s1__9"  # no N: an expected-value agent


def test_run_folder_config_and_default_name(tmp_path, read_eval_csv):
    """A run without --run-name gets the default name (its setting included); config.json holds every
    flag, the distortion's default eta, the script and the device; a finished run's --resume returns
    its summary.json and trains nothing."""
    algo = load_algo("sac_qr")
    args = dict(tiny_for("sac_qr"), env="Pendulum-v1", total_timesteps=60, eval_freq=60, output_dir=str(tmp_path),
                risk="wang", reward_noise=0.5)
    result = train_in_process(algo, args)
    run_dir = result["run_dir"]
    assert run_dir.startswith(f"{tmp_path}/Pendulum-v1__sac_qr__N5__s3__rnoise0.5__wang-0.75__"), run_dir
    with open(f"{run_dir}/config.json") as f:
        config = json.load(f)
    assert config["risk"] == "wang" and config["risk_param"] == -0.75 and config["reward_noise"] == 0.5
    assert config["algo"] == "sac_qr" and config["device"] == "cpu" and config["hidden_dim"] == 32
    with open(f"{run_dir}/summary.json") as f:
        assert json.load(f) == result
    assert result["steps"] == 60 and result["algo"] == "sac_qr" and result["n_quantiles"] == 5

    name = run_dir.rsplit("/", 1)[1]
    eval_csv = open(f"{run_dir}/eval.csv").read()
    again = train_in_process(algo, dict(args, run_name=name, resume=True))
    assert again == result  # the summary of the finished run: nothing more is trained (a larger total continues it)
    assert open(f"{run_dir}/eval.csv").read() == eval_csv


def test_unwritable_output_dir(tmp_path):
    regular_file = tmp_path / "a_file"
    regular_file.write_text("not a folder")
    with pytest.raises(UserError, match="cannot write the output folder .*a_file"):
        Run(RunArgs(env="Pendulum-v1", output_dir=str(regular_file / "runs"), run_name="r"), "sac_qr.py")
    assert regular_file.read_text() == "not a folder"


def test_unwritable_output_dir_on_a_bullet_task_is_one_line(run_script_argv, assert_error_exit, tmp_path):
    """From the command line, on a Bullet task: its banner on stderr must not come before the one line."""
    regular_file = tmp_path / "a_file"
    regular_file.write_text("not a folder")
    flags = cli_flags(**dict(tiny_for("sac_qr"), env="HopperBulletEnv-v0", total_timesteps=60,
                             output_dir=str(regular_file / "runs")))
    line = assert_error_exit(run_script_argv("sac_qr", *flags), code=2)
    assert "a_file" in line, line


# ---------------------------------------------------------------------------------------------
# The tasks: make_env, to_env_action, evaluate
# ---------------------------------------------------------------------------------------------

BAD_TASKS = {
    "unknown-env": ("NoSuchEnv-v0", "unknown environment 'NoSuchEnv-v0'"),
    "discrete-actions": ("CartPole-v1", "'CartPole-v1' has a Discrete action space; this script needs a Box"),
    "unbounded-actions": ("tests.line_env:Unbounded-v0", "unbounded action space"),
    "image-observations": ("tests.line_env:Image-v0", "needs a flat Box observation space"),
    "unknown-module": ("no_such_module:Env-v0", "unknown environment 'no_such_module:Env-v0'"),
}


@pytest.mark.parametrize("case", BAD_TASKS, ids=list(BAD_TASKS))
def test_make_env_refuses(case):
    env_id, message = BAD_TASKS[case]
    with pytest.raises(UserError) as error:
        make_env(env_id)
    assert message in str(error.value), str(error.value)


def test_a_refused_task_leaves_no_run_folder(tmp_path):
    with pytest.raises(UserError, match="NoSuchEnv"):
        Run(RunArgs(env="NoSuchEnv-v0", output_dir=str(tmp_path), run_name="r"), "sac_qr.py")
    assert not any(tmp_path.iterdir())


def test_make_env_without_pybullet(monkeypatch):
    monkeypatch.setitem(sys.modules, "pybullet_envs_gymnasium", None)  # importing it raises ImportError
    monkeypatch.delitem(gym.registry, "HopperBulletEnv-v0", raising=False)  # as in a process that never imported it
    make_env("Pendulum-v1").close()
    with pytest.raises(UserError, match="pybullet_envs_gymnasium is not installed"):
        make_env("HopperBulletEnv-v0")


def test_without_pybullet_the_other_tasks_run(run_script_argv, tmp_path):
    """A machine without pybullet (a GPU image, say) still runs the other tasks: nothing a script imports
    needs it (a stand-in pybullet_envs_gymnasium that fails to import, in a real process). A Bullet id
    then is the UserError above, which main() prints as one line (test_main_exit_statuses)."""
    stand_in = tmp_path / "stand_in"
    stand_in.mkdir()
    (stand_in / "pybullet_envs_gymnasium.py").write_text('raise ImportError("No module named pybullet")\n')
    flags = cli_flags(**dict(tiny_for("sac_qr"), total_timesteps=60, eval_freq=60, output_dir=str(tmp_path / "runs")))
    proc = run_script_argv("sac_qr", "--env", "Pendulum-v1", *flags, pythonpath=[stand_in])
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_to_env_action_maps_the_normalised_box():
    space = gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 10.0], np.float32))
    np.testing.assert_allclose(to_env_action(np.array([-1.0, -1.0]), space), [-2.0, 0.0])
    np.testing.assert_allclose(to_env_action(np.array([1.0, 1.0]), space), [2.0, 10.0])
    np.testing.assert_allclose(to_env_action(np.array([0.0, 0.5]), space), [0.0, 7.5])


def test_evaluate_runs_deterministic_episodes():
    """evaluate(): the mean and std of the returns of whole episodes of actor.act, actions mapped to the box."""
    class Push:  # a = 1 in the normalised box: +2 in Line's [-2, 2], x grows by 0.2 a step from 0.5
        def act(self, obs):
            return torch.ones(1)

    env = make_env("tests.line_env:Line-v0")
    env.reset(seed=0)
    mean, std = evaluate(Push(), env, 2, "cpu")
    xs = 0.5 + 0.2 * np.arange(1, 26)
    assert mean == pytest.approx(-(xs ** 2 + 0.04).sum(), rel=1e-5) and std == 0.0


# ---------------------------------------------------------------------------------------------
# The non-finite flag
# ---------------------------------------------------------------------------------------------


def test_non_finite_flag_names_the_first_bad_step_and_only_when_checked():
    flag = NonFiniteFlag(torch.device("cpu"))
    flag.record(5, torch.tensor(1.0), torch.tensor(-2.0))
    flag.check()  # all finite: nothing
    flag.record(6, torch.tensor(1.0), torch.tensor(float("nan")))  # recorded, not raised: no sync here
    flag.record(7, torch.tensor(float("inf")))
    flag.record(8, torch.tensor(0.0))
    with pytest.raises(FloatingPointError, match=r"non-finite loss at step 6$"):
        flag.check()


def test_a_resumed_runs_event_file_is_read_after_the_stopped_runs(tmp_path, monkeypatch):
    """TensorBoard reads a folder's event files in name order: a file named in this very second, by
    a host name that sorts after any (~), would come after a new writer's file of the same second;
    after_event_files waits into the next second, so the new file sorts last."""
    from torch.utils.tensorboard import SummaryWriter

    now = int(time.time())
    stopped = tmp_path / f"events.out.tfevents.{now:010d}.~.1.9"
    stopped.write_bytes(b"")
    (tmp_path / f"events.out.tfevents.{now - 100:010d}.~.1.8").write_bytes(b"")  # an older one: no matter
    after_event_files(str(tmp_path))
    assert time.time() >= now + 1
    with SummaryWriter(str(tmp_path)) as writer:
        writer.add_scalar("x", 1.0, 1)
    newest = sorted(p.name for p in tmp_path.iterdir())[-1]
    assert newest != stopped.name and newest.startswith("events.out.tfevents.")
    # a file dated ahead by a skewed clock is not waited for, nor is a folder without event files
    slept = []
    monkeypatch.setattr(time, "sleep", slept.append)
    (tmp_path / f"events.out.tfevents.{now + 3600:010d}.~.1.7").write_bytes(b"")
    after_event_files(str(tmp_path))
    (tmp_path / "empty").mkdir()
    after_event_files(str(tmp_path / "empty"))
    assert slept == []


# ---------------------------------------------------------------------------------------------
# --resume of a finished run with another --total-timesteps (issue 38; the continued run itself:
# tests/test_resume.py, per script)
# ---------------------------------------------------------------------------------------------


def test_a_finished_run_is_continued_only_to_more_steps(tmp_path, capsys):
    """Fewer steps than it has: refused in one line, the folder untouched; without its checkpoint
    (--no-keep-checkpoint): refused likewise; the same total: nothing to do."""
    from tests.conftest import TINY
    from utils.checks import UserError

    m = load_algo("td3_qr")
    args = dict(TINY, env="Pendulum-v1", total_timesteps=120, eval_freq=60, output_dir=str(tmp_path), run_name="run")
    first = train_in_process(m, args)
    summary = (tmp_path / "run" / "summary.json").read_text()
    assert train_in_process(m, dict(args, resume=True)) == first  # the same total: finished already
    with pytest.raises(UserError, match="has 120 steps already: --total-timesteps 60 would be fewer"):
        train_in_process(m, dict(args, total_timesteps=60, resume=True))
    assert (tmp_path / "run" / "summary.json").read_text() == summary and (tmp_path / "run" / "checkpoint.pt").exists()
    train_in_process(m, dict(args, run_name="bare", keep_checkpoint=False))
    assert not (tmp_path / "bare" / "checkpoint.pt").exists()
    with pytest.raises(UserError, match="without its checkpoint.pt .* cannot be continued"):
        train_in_process(m, dict(args, run_name="bare", total_timesteps=240, resume=True))
    assert (tmp_path / "bare" / "summary.json").exists()


def test_calibration_freq_calibrates_at_its_multiples(tmp_path):
    """--calibration-freq 200 with evaluations every 100 steps: calibration.csv has the rows of 200 and 400."""
    from tests.conftest import TINY

    m = load_algo("sac_qr")
    train_in_process(m, dict(TINY, env="Pendulum-v1", total_timesteps=400, eval_freq=100, calibration_episodes=1,
                             calibration_freq=200, output_dir=str(tmp_path), run_name="run"))
    rows = (tmp_path / "run" / "calibration.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == [200, 400]
    assert len((tmp_path / "run" / "eval.csv").read_text().splitlines()) == 1 + 4
