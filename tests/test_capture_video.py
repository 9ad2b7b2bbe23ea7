"""utils.video's recorder, and --capture-video (utils.run, once): the first episode of every
--video-freq-th evaluation as an MP4 in the run folder's videos/, with the evaluations themselves unchanged."""

import importlib.util

import gymnasium as gym
import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np
import pytest

from tests.conftest import load_algo, tiny_for, train_in_process

class Gray(gym.Env):
    """Episodes of 7 steps; frame i of an episode (0: after the reset) is 49 x 65 of gray 30 i."""

    metadata = {"render_fps": 10}
    observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))
    render_mode = "rgb_array"

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(1, dtype=np.float32), 0.0, self.t == 7, False, {}

    def render(self):
        return np.full((49, 65, 3), 30 * self.t, dtype=np.uint8)


def test_recorder_writes_every_frame_of_the_episodes_it_is_asked_for(tmp_path):
    from utils.video import EpisodeVideos

    env = EpisodeVideos(Gray(), str(tmp_path / "videos"), trigger=lambda k: k % 2 == 0, name_prefix="a")
    for k in range(3):
        env.name_prefix = f"p{k}"  # read at the reset
        env.reset()
        for _ in range(7):
            env.step(np.zeros(1))
        if k == 0:  # complete when its episode ends, before any close()
            frames = iio.imread(tmp_path / "videos" / "p0-episode-0.mp4", index=None)
    env.close()
    assert sorted(p.name for p in (tmp_path / "videos").iterdir()) == ["p0-episode-0.mp4", "p2-episode-2.mp4"]
    assert frames.shape == (8, 48, 64, 3)  # the reset's frame and one per step, cropped to even sides
    assert np.abs(frames.mean(axis=(1, 2, 3)) - 30 * np.arange(8)).max() < 3  # in order (H.264 is lossy)
    n_frames, secs = imageio_ffmpeg.count_frames_and_secs(str(tmp_path / "videos" / "p2-episode-2.mp4"))
    assert n_frames == 8 and secs == pytest.approx(0.8, abs=0.05)  # at the task's render_fps


def test_a_200_step_pendulum_episode_is_201_frames(tmp_path):
    """gymnasium's RecordVideo (moviepy) wrote this episode as 200 frames: its last one was lost."""
    from utils.envs import make_env
    from utils.video import EpisodeVideos

    env = EpisodeVideos(make_env("Pendulum-v1", render_mode="rgb_array"), str(tmp_path), lambda k: True, "pendulum")
    env.reset(seed=1)
    steps, done = 0, False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps, done = steps + 1, terminated or truncated
    env.close()
    assert steps == 200
    assert imageio_ffmpeg.count_frames_and_secs(str(tmp_path / "pendulum-episode-0.mp4"))[0] == 201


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
        assert any(n_frames == length + 1 for length in lengths), (n_frames, lengths)  # after the reset, each step


@pytest.mark.skipif(importlib.util.find_spec("pygame") is not None, reason="pygame is installed: Pendulum renders")
def test_a_task_that_cannot_render_is_one_error(run_script, assert_error_exit, tmp_path):
    proc = run_script("sac_qr", **dict(tiny_for("sac_qr"), env="Pendulum-v1", total_timesteps=200,
                                        output_dir=str(tmp_path), run_name="r", capture_video=True))
    line = assert_error_exit(proc, code=2)
    assert "--capture-video" in line and "Pendulum-v1" in line
    assert not (tmp_path / "r").exists()  # a rejected run leaves no folder
