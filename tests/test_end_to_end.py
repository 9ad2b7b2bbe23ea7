"""Whole runs of every script: the command line (--help, a Pendulum run's flags and exit), the
outputs, logs and the saved model (one run per script and env), and the same seed's same run."""

import dataclasses
import json
import math
import sys
from dataclasses import asdict

import gymnasium as gym
import numpy as np
import pytest
import torch

TRAINING_TAGS = ["losses/critic_loss", "losses/actor_loss", "values/q_mean"]
EVAL_TAGS = ["eval/mean_return", "eval/std_return"]
SAC_TAGS = ["losses/alpha"]
SPS_EVERY = 100  # the scripts write charts/SPS every --log-freq (default 100) environment steps


def make_env(env_id):
    import pybullet_envs_gymnasium  # noqa: F401  (registers the Bullet ids)

    return gym.make(env_id)


def test_help_lists_every_flag(algo, monkeypatch, capsys):
    """`python algos/X.py --help` (main() as the script calls it): exit 0, and every field of its Args,
    the method's and the run's (utils.run.RunArgs), is a flag; nothing is trained."""
    from utils.run import main

    def no_training(args):
        raise AssertionError("--help must not train")

    monkeypatch.setattr(sys, "argv", [f"{algo.__name__.removeprefix('algos_')}.py", "--help"])
    monkeypatch.setenv("COLUMNS", "200")  # one flag per line, however tyro wraps
    with pytest.raises(SystemExit) as exit_:
        main(no_training, algo.Args)
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for field in dataclasses.fields(algo.Args):
        assert f"--{field.name.replace('_', '-')}" in out, field.name


def test_command_line_run(algo, e2e_runs, read_eval_csv):
    """The Pendulum run, from the command line (sac_qr's a process, the others' main() in this process):
    exit 0, no traceback, and main()'s last line names the final evaluation (eval.csv's last row) and
    the run folder."""
    e2e_run = e2e_runs(algo, "Pendulum-v1")
    assert e2e_run.proc.returncode == 0, e2e_run.proc.stderr
    assert "Traceback" not in e2e_run.proc.stderr
    _, rows = read_eval_csv(e2e_run.run_dir / "eval.csv")
    last = e2e_run.proc.stdout.strip().splitlines()[-1]
    assert last.startswith(f"final evaluation: {float(rows[-1][1]):.2f} +- {float(rows[-1][2]):.2f}; outputs in "), last
    assert last.endswith(f"outputs in {e2e_run.run_dir}"), last


def test_config_json_holds_all_args(e2e_run):
    with open(e2e_run.run_dir / "config.json") as f:
        config = json.load(f)
    expected = asdict(e2e_run.module.Args(**e2e_run.args))  # the flags given, the defaults for the rest
    assert set(expected) <= set(config)
    assert {key: config[key] for key in expected} == expected


def test_eval_csv(e2e_run, read_eval_csv, eval_steps):
    header, rows = read_eval_csv(e2e_run.run_dir / "eval.csv")
    assert header[:3] == ["step", "mean_return", "std_return"]
    steps = [int(row[0]) for row in rows]
    assert steps == eval_steps(e2e_run.args["total_timesteps"], e2e_run.args["eval_freq"])
    for row in rows:
        mean, std = float(row[1]), float(row[2])
        assert math.isfinite(mean)
        assert std == 0.0  # one evaluation episode


def test_tensorboard_tags(e2e_run, read_scalars, read_eval_csv):
    scalars = read_scalars(e2e_run.run_dir)
    args = e2e_run.args
    expected = TRAINING_TAGS + EVAL_TAGS + ["charts/episodic_return"]
    if e2e_run.name.startswith("sac_"):
        expected += SAC_TAGS
    if args["total_timesteps"] >= SPS_EVERY:
        expected.append("charts/SPS")
    missing = [tag for tag in expected if tag not in scalars]
    assert not missing, f"missing tags {missing}; present: {sorted(scalars)}"

    # the evaluation scalars are the rows of eval.csv
    _, rows = read_eval_csv(e2e_run.run_dir / "eval.csv")
    assert [s for s, _ in scalars["eval/mean_return"]] == [int(row[0]) for row in rows]
    np.testing.assert_allclose([v for _, v in scalars["eval/mean_return"]], [float(row[1]) for row in rows],
                               rtol=1e-5, atol=1e-3)
    # training scalars only once learning has started, all finite
    for tag in TRAINING_TAGS + (SAC_TAGS if e2e_run.name.startswith("sac_") else []):
        points = scalars[tag]
        assert points and all(step > args["learning_starts"] for step, _ in points), (tag, points)
        assert all(math.isfinite(value) for _, value in points), (tag, points)
    if "charts/SPS" in expected:
        assert [s for s, _ in scalars["charts/SPS"]] == list(range(SPS_EVERY, args["total_timesteps"] + 1, SPS_EVERY))
        assert all(v > 0 for _, v in scalars["charts/SPS"])


def test_pendulum_episodes_end_at_time_limit(algo, e2e_runs, read_scalars):
    # every Pendulum episode ends at the 200-step time limit (truncated: it bootstraps), and a new one starts
    e2e_run = e2e_runs(algo, "Pendulum-v1")
    returns = read_scalars(e2e_run.run_dir)["charts/episodic_return"]
    assert [s for s, _ in returns] == list(range(200, e2e_run.args["total_timesteps"] + 1, 200))
    # Pendulum's reward per step lies in [-(pi^2 + 0.1 * 8^2 + 0.001 * 2^2), 0] = [-16.27, 0]
    assert all(-16.28 * 200 <= r <= 0 for _, r in returns)


def test_model_loads_and_acts(e2e_run):
    saved = torch.load(e2e_run.run_dir / "model.pt", weights_only=True)
    for key in ["obs_dim", "act_dim", "hidden_dim", "actor"]:
        assert key in saved
    env = make_env(e2e_run.env_id)
    assert saved["obs_dim"] == env.observation_space.shape[0]
    assert saved["act_dim"] == env.action_space.shape[0]
    assert saved["hidden_dim"] == e2e_run.args["hidden_dim"]
    actor = e2e_run.module.Actor(saved["obs_dim"], saved["act_dim"], saved["hidden_dim"])
    actor.load_state_dict(saved["actor"])  # strict: the same parameters, no more, no fewer

    obs, _ = env.reset(seed=0)
    observations = [obs]
    for _ in range(7):
        obs, *_ = env.step(env.action_space.sample())
        observations.append(obs)
    env.close()
    with torch.no_grad():
        one = actor.act(torch.as_tensor(observations[0], dtype=torch.float32))
        batch = actor.act(torch.as_tensor(np.stack(observations), dtype=torch.float32))
    assert one.shape == (saved["act_dim"],)
    assert batch.shape == (len(observations), saved["act_dim"])
    assert torch.isfinite(batch).all()
    assert (batch.abs() <= 1.0).all()
    torch.testing.assert_close(batch[0], one)  # deterministic


def test_same_seed_same_run(algo, e2e_runs, read_eval_csv, tmp_path):
    # a second run with the same flags, seed included, evaluates and learns exactly the same. On Hopper
    # (random steps, updates, episodes ended by falls, evaluations), in this process as the first run;
    # tests/test_resume.py compares runs of every script on a deterministic task as well
    from tests.conftest import train_in_process

    e2e_run = e2e_runs(algo, "HopperBulletEnv-v0")
    train_in_process(e2e_run.module, dict(e2e_run.args, output_dir=str(tmp_path)))
    rows = [read_eval_csv(d / "eval.csv")[1] for d in [e2e_run.run_dir, tmp_path / "fixed"]]
    assert [row[:3] for row in rows[1]] == [row[:3] for row in rows[0]]  # all but wall_time
    models = [torch.load(d / "model.pt", weights_only=True) for d in [e2e_run.run_dir, tmp_path / "fixed"]]
    for net in ("actor", "critic"):
        for key, value in models[0][net].items():
            assert torch.equal(models[1][net][key], value), (net, key)
