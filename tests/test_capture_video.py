"""--capture-video: the first episode of every --video-freq-th evaluation as an MP4 in the run
folder's videos/, with the evaluations themselves unchanged."""

import importlib.util

import imageio_ffmpeg
import pytest

from tests.conftest import tiny_for

# PyBullet renders it headless; an untrained policy drops the pole within a few dozen steps, and
# its reward is 1 per step, so each evaluation episode's return is its length
ENV = "InvertedPendulumBulletEnv-v0"


@pytest.mark.parametrize("name", ["td3_qr", "sac_iqn"])
def test_videos_of_evaluations_and_same_evaluations(name, run_script, read_eval_csv, tmp_path):
    runs = {}
    for capture in (False, True):
        args = dict(tiny_for(name), env=ENV, total_timesteps=200, learning_starts=100, eval_freq=100,
                    eval_episodes=2, output_dir=str(tmp_path), run_name=f"capture_{capture}", capture_video=capture,
                    video_freq=1)
        proc = run_script(name, **args)
        assert proc.returncode == 0, proc.stderr[-2000:]
        runs[capture] = tmp_path / f"capture_{capture}"
    rows = {capture: read_eval_csv(d / "eval.csv")[1] for capture, d in runs.items()}
    assert [r[:3] for r in rows[True]] == [r[:3] for r in rows[False]]  # rendering changes no episode
    assert not (runs[False] / "videos").exists()
    videos = sorted(p.name for p in (runs[True] / "videos").iterdir())
    # the first of the 2 episodes of each evaluation: the wrapper's episodes 0 and 2
    assert videos == ["eval-step100-episode-0.mp4", "eval-step200-episode-2.mp4"]
    for row, video in zip(rows[True], videos):
        path = runs[True] / "videos" / video
        assert path.read_bytes()[4:8] == b"ftyp"  # an ISO media file starts with its ftyp box
        mean, std = float(row[1]), float(row[2])
        lengths = {round(mean - std), round(mean + std)}  # the two episodes' returns are their lengths
        n_frames, _ = imageio_ffmpeg.count_frames_and_secs(str(path))
        # the frame after the reset, then one per step; moviepy's writer may drop the last one (it
        # counts frames as duration x fps in floating point: 14 frames at 60 fps can come out as 13)
        assert any(n_frames in (length, length + 1) for length in lengths), (n_frames, lengths)


def test_video_freq_skips_evaluations(run_script, tmp_path):
    args = dict(tiny_for("td3_qr"), env=ENV, total_timesteps=300, learning_starts=100, eval_freq=100,
                eval_episodes=1, output_dir=str(tmp_path), run_name="r", capture_video=True, video_freq=2)
    proc = run_script("td3_qr", **args)
    assert proc.returncode == 0, proc.stderr[-2000:]
    # evaluations at 100, 200, 300: the 1st and the 3rd are recorded
    assert sorted(p.name for p in (tmp_path / "r" / "videos").iterdir()) == [
        "eval-step100-episode-0.mp4", "eval-step300-episode-2.mp4"]


@pytest.mark.skipif(importlib.util.find_spec("pygame") is not None, reason="pygame is installed: Pendulum renders")
def test_a_task_that_cannot_render_is_one_error(run_script, assert_error_exit, tmp_path):
    proc = run_script("sac_qr", **dict(tiny_for("sac_qr"), env="Pendulum-v1", total_timesteps=200,
                                        output_dir=str(tmp_path), run_name="r", capture_video=True))
    line = assert_error_exit(proc, code=2)
    assert "--capture-video" in line and "Pendulum-v1" in line
    assert not (tmp_path / "r").exists()  # a rejected run leaves no folder
