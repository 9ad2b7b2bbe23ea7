"""--capture-video (utils.run, once): the first episode of every --video-freq-th evaluation as an MP4
in the run folder's videos/, with the evaluations themselves unchanged."""

import importlib.util

import imageio_ffmpeg
import pytest

from tests.conftest import load_algo, tiny_for, train_in_process

# PyBullet renders it headless; an untrained policy drops the pole within a few dozen steps, and
# its reward is 1 per step, so each evaluation episode's return is its length
ENV = "InvertedPendulumBulletEnv-v0"


def test_videos_of_every_second_evaluation_and_same_evaluations(read_eval_csv, tmp_path):
    algo = load_algo("td3_qr")
    runs = {}
    for capture in (False, True):
        args = dict(tiny_for("td3_qr"), env=ENV, total_timesteps=300, learning_starts=100, eval_freq=100,
                    eval_episodes=2, output_dir=str(tmp_path), run_name=f"capture_{capture}", capture_video=capture,
                    video_freq=2)
        train_in_process(algo, args)
        runs[capture] = tmp_path / f"capture_{capture}"
    rows = {capture: read_eval_csv(d / "eval.csv")[1] for capture, d in runs.items()}
    assert [r[:3] for r in rows[True]] == [r[:3] for r in rows[False]]  # rendering changes no episode
    assert not (runs[False] / "videos").exists()
    videos = sorted(p.name for p in (runs[True] / "videos").iterdir())
    # evaluations at 100, 200, 300 of 2 episodes each: the 1st and the 3rd are recorded, the first
    # episode of each, which the recorder counts as its episodes 0 and 4
    assert videos == ["eval-step100-episode-0.mp4", "eval-step300-episode-4.mp4"]
    for row, video in zip([rows[True][0], rows[True][2]], videos):
        path = runs[True] / "videos" / video
        assert path.read_bytes()[4:8] == b"ftyp"  # an ISO media file starts with its ftyp box
        mean, std = float(row[1]), float(row[2])
        lengths = {round(mean - std), round(mean + std)}  # the two episodes' returns are their lengths
        n_frames, _ = imageio_ffmpeg.count_frames_and_secs(str(path))
        # the frame after the reset, then one per step; moviepy's writer may drop the last one (it
        # counts frames as duration x fps in floating point: 14 frames at 60 fps can come out as 13)
        assert any(n_frames in (length, length + 1) for length in lengths), (n_frames, lengths)


@pytest.mark.skipif(importlib.util.find_spec("pygame") is not None, reason="pygame is installed: Pendulum renders")
def test_a_task_that_cannot_render_is_one_error(run_script, assert_error_exit, tmp_path):
    proc = run_script("sac_qr", **dict(tiny_for("sac_qr"), env="Pendulum-v1", total_timesteps=200,
                                        output_dir=str(tmp_path), run_name="r", capture_video=True))
    line = assert_error_exit(proc, code=2)
    assert "--capture-video" in line and "Pendulum-v1" in line
    assert not (tmp_path / "r").exists()  # a rejected run leaves no folder
