"""--track: a Weights & Biases run (offline here) with the config and every TensorBoard scalar."""

import importlib.util

import pytest

from tests.conftest import cli_flags, tiny_for

TRACKED_TAGS = ["losses/critic_loss", "eval/mean_return", "charts/SPS"]


@pytest.mark.skipif(importlib.util.find_spec("wandb") is None,
                    reason="wandb is not installed (pip install -r requirements-track.txt)")
@pytest.mark.parametrize("name,env_id,capture", [("td3_qr", "InvertedPendulumBulletEnv-v0", True),
                                                 ("sac_fqf", "Pendulum-v1", False)])
def test_offline_run_holds_config_and_scalars(name, env_id, capture, run_script, read_scalars, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    args = dict(tiny_for(name), env=env_id, total_timesteps=200, learning_starts=100, eval_freq=100, eval_episodes=2,
                output_dir=str(tmp_path), run_name="tracked", track=True, wandb_project_name="tests",
                capture_video=capture, video_freq=1)
    proc = run_script(name, **args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    offline = list((tmp_path / "tracked" / "wandb").glob("offline-run-*"))
    assert len(offline) == 1, offline
    # the run's record (protocol buffers: its strings are plain bytes) holds the config, the scalars'
    # tags and their values (as JSON numbers)
    record = next(offline[0].glob("run-*.wandb")).read_bytes()
    for text in [b"n_quantiles", b"wandb_project_name", name.encode(), *(tag.encode() for tag in TRACKED_TAGS)]:
        assert text in record, text
    for _, value in read_scalars(tmp_path / "tracked")["eval/mean_return"]:
        assert str(value)[:7].encode() in record, value
    # with --capture-video, each evaluation's video (here 2) is sent along
    sent = list((offline[0] / "files").rglob("*.mp4"))
    assert len(sent) == (2 if capture else 0), sent


def test_without_wandb_one_error_and_no_folder(run_script_argv, assert_error_exit, tmp_path):
    fake = tmp_path / "fake"
    (fake / "wandb").mkdir(parents=True)  # a wandb whose import fails, as where it is not installed
    (fake / "wandb" / "__init__.py").write_text("raise ImportError('No module named wandb')\n")
    flags = cli_flags(**dict(tiny_for("sac_qr"), env="Pendulum-v1", total_timesteps=200,
                             output_dir=str(tmp_path / "out"), run_name="r", track=True))
    line = assert_error_exit(run_script_argv("sac_qr", *flags, pythonpath=[fake]), code=2)
    assert "--track" in line and "requirements-track.txt" in line
    assert not (tmp_path / "out" / "r").exists()
