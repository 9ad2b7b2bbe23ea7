"""Bad input, a direct call of train(), and a run stopped by a non-finite loss."""

import json
import math
import re

import pytest

from tests import nan_env
from tests.conftest import cli_flags, tiny_for


@pytest.fixture
def quick(tiny_args):
    """Every case is otherwise a tiny Pendulum run, so a script that misses the mistake still ends
    soon (and the test then fails on its exit status 0)."""
    return dict(tiny_args, env="Pendulum-v1", total_timesteps=60, eval_freq=60)


BAD_INPUTS = {
    "unknown-env": (dict(env="NoSuchEnv-v0"), "NoSuchEnv"),
    "discrete-actions": (dict(env="CartPole-v1"), "CartPole"),
    "zero-quantiles": (dict(n_quantiles=0), "n-quantiles"),
    "gamma-above-one": (dict(gamma=1.5), "gamma"),
}


@pytest.mark.parametrize("case", BAD_INPUTS, ids=list(BAD_INPUTS))
def test_bad_input(algo, quick, case, run_script, assert_error_exit, tmp_path):
    overrides, named = BAD_INPUTS[case]
    proc = run_script(algo, **dict(quick, output_dir=str(tmp_path), **overrides))
    line = assert_error_exit(proc)
    assert named.lower() in line.lower(), line  # the message names what is wrong
    assert not any(tmp_path.iterdir()), "a rejected run must not leave a run folder"


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "HopperBulletEnv-v0"])
def test_unwritable_output_dir(algo, quick, env_id, run_script, assert_error_exit, tmp_path):
    # with a Bullet env too: its banner on stderr must not come before the one-line error
    regular_file = tmp_path / "a_file"
    regular_file.write_text("not a folder")
    proc = run_script(algo, **dict(quick, env=env_id, output_dir=str(regular_file / "runs")))
    line = assert_error_exit(proc)
    assert "a_file" in line, line
    assert regular_file.read_text() == "not a folder"


def test_train_called_directly(algo, quick, tmp_path, read_eval_csv):
    args = algo.Args(**dict(quick, total_timesteps=120, output_dir=str(tmp_path), run_name="direct"))
    result = algo.train(args)
    assert isinstance(result, dict)
    assert isinstance(result["final_mean_return"], float)
    assert math.isfinite(result["final_mean_return"])
    assert -16.28 * 200 <= result["final_mean_return"] <= 0  # Pendulum's return range
    _, rows = read_eval_csv(tmp_path / "direct" / "eval.csv")
    assert [int(row[0]) for row in rows] == [60, 120]
    assert result["final_mean_return"] == pytest.approx(float(rows[-1][1]), abs=1e-4)  # the last evaluation


def test_non_finite_loss_stops_the_run(algo, tiny_args, run_script, assert_error_exit, tmp_path, read_eval_csv):
    total, eval_freq = 400, 50
    proc = run_script(algo, **dict(
        tiny_args, env="tests.nan_env:NanReward-v0", total_timesteps=total, eval_freq=eval_freq,
        output_dir=str(tmp_path), run_name="nan"))
    line = assert_error_exit(proc, code=1)
    match = re.search(r"\bstep\s+(\d+)", line)
    assert match, f"the message must name the step: {line}"
    step = int(match.group(1))
    # rewards turn NaN after NAN_AFTER steps; a NaN transition is in a batch of 32 a few steps later
    assert nan_env.NAN_AFTER < step < total, line

    run_dir = tmp_path / "nan"
    with open(run_dir / "config.json") as f:
        assert json.load(f)["env"] == "tests.nan_env:NanReward-v0"
    header, rows = read_eval_csv(run_dir / "eval.csv")
    assert header[:3] == ["step", "mean_return", "std_return"]
    assert [int(row[0]) for row in rows] == list(range(eval_freq, step, eval_freq))  # the evaluations before it
    assert (run_dir / "model.pt").is_file()  # saved at those evaluations


def test_without_pybullet_only_the_bullet_tasks_are_missing(run_script_argv, assert_error_exit, tmp_path):
    """A machine without pybullet (a GPU image, say) still runs the other tasks; a Bullet id then gets
    one error line that says what is missing. As a user meets it (a subprocess) for one script; the
    others' make_env in-process below."""
    stand_in = tmp_path / "stand_in"
    stand_in.mkdir()
    (stand_in / "pybullet_envs_gymnasium.py").write_text('raise ImportError("No module named pybullet")\n')
    flags = cli_flags(**dict(tiny_for("sac_qr"), total_timesteps=60, eval_freq=60, output_dir=str(tmp_path / "runs")))
    proc = run_script_argv("sac_qr", "--env", "Pendulum-v1", *flags, pythonpath=[stand_in])
    assert proc.returncode == 0, proc.stderr[-2000:]
    proc = run_script_argv("sac_qr", "--env", "HopperBulletEnv-v0", *flags, pythonpath=[stand_in])
    assert "pybullet_envs_gymnasium is not installed" in assert_error_exit(proc)


def test_make_env_without_pybullet(algo, monkeypatch):
    import sys

    import gymnasium as gym

    monkeypatch.setitem(sys.modules, "pybullet_envs_gymnasium", None)  # importing it raises ImportError
    monkeypatch.delitem(gym.registry, "HopperBulletEnv-v0", raising=False)  # as in a process that never imported it
    algo.make_env("Pendulum-v1").close()
    with pytest.raises(algo.UserError, match="pybullet_envs_gymnasium is not installed"):
        algo.make_env("HopperBulletEnv-v0")
