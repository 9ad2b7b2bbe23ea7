"""--track (utils.tracking, once): a Weights & Biases run (offline here) with the config, every
TensorBoard scalar and the videos; --resume continues the same W&B run; without wandb, one error."""

import importlib.util
import sys

import pytest

from tests.conftest import cli_flags, tiny_for

TRACKED_TAGS = ["losses/critic_loss", "eval/mean_return", "charts/SPS"]
needs_wandb = pytest.mark.skipif(importlib.util.find_spec("wandb") is None,
                                 reason="wandb is not installed (pip install -r requirements-track.txt)")


@pytest.fixture
def offline(monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")


@needs_wandb
def test_offline_run_holds_config_scalars_and_videos(offline, run_script, read_scalars, tmp_path):
    name = "td3_qr"
    args = dict(tiny_for(name), env="InvertedPendulumBulletEnv-v0", total_timesteps=200, learning_starts=100,
                eval_freq=100, eval_episodes=2, output_dir=str(tmp_path), run_name="tracked", track=True,
                wandb_project_name="tests", capture_video=True, video_freq=1)
    proc = run_script(name, **args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    offline_runs = list((tmp_path / "tracked" / "wandb").glob("offline-run-*"))
    assert len(offline_runs) == 1, offline_runs
    run_id = (tmp_path / "tracked" / "wandb_id").read_text().strip()  # the id W&B was given: its run's
    assert offline_runs[0].name.endswith(f"-{run_id}") and (offline_runs[0] / f"run-{run_id}.wandb").exists()
    # the run's record (protocol buffers: its strings are plain bytes) holds the config, the scalars'
    # tags and their values (as JSON numbers)
    record = next(offline_runs[0].glob("run-*.wandb")).read_bytes()
    for text in [b"n_quantiles", b"wandb_project_name", name.encode(), *(tag.encode() for tag in TRACKED_TAGS)]:
        assert text in record, text
    for _, value in read_scalars(tmp_path / "tracked")["eval/mean_return"]:
        assert str(value)[:7].encode() in record, value
    # with --capture-video, each evaluation's video (here 2) is sent along
    sent = list((offline_runs[0] / "files").rglob("*.mp4"))
    assert len(sent) == 2, sent


def test_resume_continues_the_same_wandb_run(monkeypatch, tmp_path):
    """The W&B id is written to the run folder (wandb_id) when tracking starts; a run stopped after its
    checkpoint and resumed with --track reads it and asks W&B for the run of that id again (resume
    "allow"). Against a stand-in wandb that records wandb.init's arguments: the real one (offline) takes
    the id it is given, as test_offline_run_holds_config_scalars_and_videos checks."""
    import types

    from tests.conftest import interrupted_run, load_algo, train_in_process

    inits = []

    class Tracker:
        def __init__(self, **kwargs):
            inits.append(kwargs)
            self.finished = False

        def finish(self):
            self.finished = True

    monkeypatch.setitem(sys.modules, "wandb", types.SimpleNamespace(init=lambda **kwargs: Tracker(**kwargs)))
    algo = load_algo("sac_qr")
    args = dict(tiny_for("sac_qr"), env="Pendulum-v1", total_timesteps=200, learning_starts=50, eval_freq=50,
                checkpoint_freq=100, output_dir=str(tmp_path), run_name="tracked", track=True,
                wandb_project_name="tests")
    interrupted_run(algo, args)
    run_id = (tmp_path / "tracked" / "wandb_id").read_text().strip()
    assert len(inits) == 1 and inits[0]["id"] == run_id and inits[0]["resume"] == "allow"
    train_in_process(algo, dict(args, resume=True))
    assert len(inits) == 2 and inits[1]["id"] == run_id and inits[1]["resume"] == "allow"
    assert (tmp_path / "tracked" / "wandb_id").read_text().strip() == run_id
    assert inits[1]["name"] == "tracked" and inits[1]["sync_tensorboard"] and inits[1]["config"]["algo"] == "sac_qr"
    # a new run folder gets an id of its own
    train_in_process(algo, dict(args, run_name="other", total_timesteps=60, eval_freq=60))
    assert inits[2]["id"] != run_id and (tmp_path / "other" / "wandb_id").read_text().strip() == inits[2]["id"]


def test_without_wandb_one_error_and_no_folder(run_script_argv, assert_error_exit, tmp_path):
    fake = tmp_path / "fake"
    (fake / "wandb").mkdir(parents=True)  # a wandb whose import fails, as where it is not installed
    (fake / "wandb" / "__init__.py").write_text("raise ImportError('No module named wandb')\n")
    flags = cli_flags(**dict(tiny_for("sac_qr"), env="Pendulum-v1", total_timesteps=200,
                             output_dir=str(tmp_path / "out"), run_name="r", track=True))
    line = assert_error_exit(run_script_argv("sac_qr", *flags, pythonpath=[fake]), code=2)
    assert "--track" in line and "requirements-track.txt" in line
    assert not (tmp_path / "out" / "r").exists()
