"""MP4s of episodes: evaluate.py --video (every episode), --capture-video (utils.run: the first episode of
every --video-freq-th evaluation) and utils.distribution's panels.

One frame after the reset and one per step, exactly, in H.264 through imageio-ffmpeg (its PyPI wheel
carries a static ffmpeg binary: no system ffmpeg needed). Not gymnasium's RecordVideo: it writes
through moviepy, which counts the frames as duration x fps in floating point and can drop the last one
(a 200-step Pendulum-v1 episode came out as 200 frames, not 201).
"""

import os

import gymnasium as gym
import numpy as np


def even(frame: np.ndarray) -> np.ndarray:
    """The frame cropped to even height and width (yuv420p needs both)."""
    return frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2]


class Mp4Writer:
    """Frames (H, W, 3) uint8 sent one at a time (add), each cropped to even H and W, as an H.264 MP4
    at `fps`; the encoder starts at the first frame, and close() finishes the file."""

    def __init__(self, path: str, fps: float):
        self.path, self.fps, self.encoder = path, fps, None

    def add(self, frame: np.ndarray):
        import imageio_ffmpeg

        frame = np.ascontiguousarray(even(np.asarray(frame, dtype=np.uint8)))
        if self.encoder is None:
            self.encoder = imageio_ffmpeg.write_frames(self.path, (frame.shape[1], frame.shape[0]), fps=self.fps,
                                                       codec="libx264", macro_block_size=2, ffmpeg_log_level="error")
            self.encoder.send(None)  # start ffmpeg
        self.encoder.send(frame)

    def close(self):
        if self.encoder is not None:
            self.encoder.close()
            self.encoder = None


class EpisodeVideos(gym.Wrapper):
    """Records the episodes trigger(k) selects, k counting the resets since wrapping from 0, each as
    video_dir/<name_prefix>-episode-<k>.mp4 (the prefix as it is at that reset). The frames stream to the
    encoder (a long episode is not held in memory), and the file is complete when its episode ends
    (terminated or truncated), at the next reset, or at close(). The env renders rgb_array frames."""

    def __init__(self, env: gym.Env, video_dir: str, trigger, name_prefix: str):
        super().__init__(env)
        self.video_dir, self.trigger, self.name_prefix = video_dir, trigger, name_prefix
        self.fps = env.metadata.get("render_fps") or 30  # RecordVideo's choice: the task's own rate
        self.episode, self.writer = -1, None
        os.makedirs(video_dir, exist_ok=True)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.finish()
        self.episode += 1
        if self.trigger(self.episode):
            self.writer = Mp4Writer(os.path.join(self.video_dir, f"{self.name_prefix}-episode-{self.episode}.mp4"),
                                    self.fps)
            self.writer.add(self.env.render())
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.writer is not None:
            self.writer.add(self.env.render())
            if terminated or truncated:
                self.finish()
        return obs, reward, terminated, truncated, info

    def finish(self):
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def close(self):
        try:
            self.finish()
        finally:
            super().close()
