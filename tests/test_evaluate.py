"""algos/evaluate.py: a trained model evaluates to what its run wrote, records MP4, rejects bad input."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import imageio_ffmpeg
import pytest
import torch

from tests.conftest import ALGOS, REPO_ROOT, tiny_trained_runs

# One evaluation, at the last step: evaluate.py's default seed then replays exactly those episodes.
ONE_EVAL = dict(total_timesteps=300, learning_starts=100, eval_freq=300, eval_episodes=2)
SUMMARY = re.compile(r"mean return over (\d+) episodes? (\S+) \+- (\S+)")
EPISODE = re.compile(r"^episode (\d+): return (\S+), length (\d+)$", re.M)


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """tiny_runs(name, env_id) -> the run folder of a finished ONE_EVAL run (trained in this process:
    the command line is tested elsewhere), made once per module."""
    return tiny_trained_runs(tmp_path_factory, "eval", ONE_EVAL, "Pendulum-v1")


def summary(proc):
    assert proc.returncode == 0, proc.stderr
    match = SUMMARY.search(proc.stdout)
    assert match, proc.stdout
    return int(match[1]), float(match[2]), float(match[3])


@pytest.mark.parametrize("name", ALGOS)
def test_final_model_reproduces_last_evaluation(name, tiny_runs, run_evaluate, evaluate_here, read_eval_csv):
    run_dir = tiny_runs(name)
    _, rows = read_eval_csv(run_dir / "eval.csv")
    assert len(rows) == 1  # only then is the last evaluation the first one, which the default seed replays
    evaluate = run_evaluate if name == "sac_qr" else evaluate_here  # sac_qr's from the command line
    episodes, mean, std = summary(evaluate(run_dir, "--episodes", ONE_EVAL["eval_episodes"]))
    assert episodes == ONE_EVAL["eval_episodes"]
    # eval.csv holds 4 decimals
    assert mean == pytest.approx(float(rows[-1][1]), abs=2e-4)
    assert std == pytest.approx(float(rows[-1][2]), abs=2e-4)


def test_model_file_path_and_seed(tiny_runs, evaluate_here, read_eval_csv):
    run_dir = tiny_runs("sac_qr")
    _, rows = read_eval_csv(run_dir / "eval.csv")
    seed = json.loads((run_dir / "config.json").read_text())["seed"]
    _, by_file, _ = summary(evaluate_here(run_dir / "model.pt", "--episodes", 2, "--seed", seed))
    assert by_file == pytest.approx(float(rows[-1][1]), abs=2e-4)
    # another seed starts the pendulum elsewhere: the seed reaches the environment
    _, other, _ = summary(evaluate_here(run_dir, "--episodes", 2, "--seed", seed + 1))
    assert other != pytest.approx(by_file, abs=1e-2)


def test_video_is_an_mp4_with_a_frame_per_step(tiny_runs, run_evaluate, tmp_path):
    # InvertedPendulumBulletEnv-v0: PyBullet renders it headless, an untrained policy drops the pole
    # within a few dozen steps, and its reward is 1 per step, so a return is a length
    run_dir = tiny_runs("td3_qr", "InvertedPendulumBulletEnv-v0")
    video_dir = tmp_path / "videos"
    proc = run_evaluate(run_dir, "--episodes", 2, "--video", video_dir)
    summary(proc)
    episodes = [(int(i), float(ret), int(length)) for i, ret, length in EPISODE.findall(proc.stdout)]
    assert [i for i, _, _ in episodes] == [0, 1]
    assert sorted(p.name for p in video_dir.iterdir()) == ["td3_qr-episode-0.mp4", "td3_qr-episode-1.mp4"]
    for i, ret, length in episodes:
        path = video_dir / f"td3_qr-episode-{i}.mp4"
        assert path.read_bytes()[4:8] == b"ftyp"  # an ISO media file starts with its ftyp box
        assert ret == length
        n_frames, _ = imageio_ffmpeg.count_frames_and_secs(str(path))
        assert n_frames == length + 1  # the frame after the reset, then one per step
        frames = iio.imread(path, index=None)
        assert frames.shape == (length + 1, 240, 320, 3)
        assert frames.min() < 128  # something was drawn: PyBullet's no-connection fallback is all white


def test_missing_run(run_evaluate, assert_error_exit, tmp_path):
    assert "no such run" in assert_error_exit(run_evaluate(tmp_path / "nothing"), 2)
    assert "no model.pt" in assert_error_exit(run_evaluate(tmp_path), 2)


def test_corrupt_model(evaluate_here, assert_error_exit, tiny_runs, tmp_path):
    truncated = tmp_path / "model.pt"
    truncated.write_bytes((tiny_runs("sac_qr") / "model.pt").read_bytes()[:200])
    assert "cannot load" in assert_error_exit(evaluate_here(truncated), 2)
    garbage = tmp_path / "garbage.pt"
    garbage.write_text("not a model\n")
    assert "cannot load" in assert_error_exit(evaluate_here(garbage), 2)


def test_unknown_algorithm_and_foreign_file(evaluate_here, assert_error_exit, tiny_runs, tmp_path):
    model = torch.load(tiny_runs("sac_qr") / "model.pt", map_location="cpu", weights_only=True)
    for algo in ["ppo", "../tests/conftest"]:
        torch.save(dict(model, algo=algo), tmp_path / "model.pt")
        assert "unknown algorithm" in assert_error_exit(evaluate_here(tmp_path / "model.pt"), 2)
    torch.save({"weights": torch.zeros(3)}, tmp_path / "model.pt")
    assert "not a model.pt" in assert_error_exit(evaluate_here(tmp_path / "model.pt"), 2)


@pytest.mark.parametrize("episodes", ["0", "-1", "two"])
def test_bad_episodes(episodes, evaluate_here, assert_error_exit, tiny_runs):
    assert "--episodes" in assert_error_exit(evaluate_here(tiny_runs("sac_qr"), "--episodes", episodes), 2)


def test_loaded_by_path_it_finds_what_the_scripts_import(tmp_path):
    """bench/experiments/risk_choice.py loads algos/evaluate.py by its path, in a process whose sys.path lacks algos/:
    evaluate.py's own imports (tasks.stochastic) and the scripts' (utils.run, ...) must still resolve."""
    code = ("import importlib.util, sys; spec = importlib.util.spec_from_file_location('evaluate', sys.argv[1]); "
            "m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m); "
            "print(m.load_script('sac_qr').Actor.__name__, list(m.NOISE_FLAGS))")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-c", code, str(Path(REPO_ROOT) / "algos" / "evaluate.py")], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split()[0] == "Actor"
    assert "reward_noise" in proc.stdout and "obs_noise" in proc.stdout
