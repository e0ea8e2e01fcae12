"""Frames of a video file at given times, decoded with PyAV (LeRobot's MP4s)."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np

from zsbr.errors import ZsbrError

# LeRobot's own default `tolerance_s`: a frame is the step's when their times differ by less.
TIMESTAMP_TOLERANCE_S = 1e-4
SEEK_AHEAD_S = 1.0  # a wanted frame further ahead than this is reached by seeking, not decoding on


class Video:
    """One open video file: frames at ascending times, decoding forward and seeking only when needed."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.container = av.open(str(path))
            self.stream = self.container.streams.video[0]
        except (av.error.FFmpegError, IndexError) as exc:
            raise ZsbrError(f"{path}: not a readable video ({exc})") from exc
        self.stream.thread_type = "AUTO"
        self._decoded = iter(())  # the decoder's frames, positioned after `_last`
        self._last = None  # the last frame decoded
        self._skipped = 0  # frames the last `_decode_to` passed over

    def close(self) -> None:
        self.container.close()

    def frames_at(self, times: np.ndarray, where: str) -> np.ndarray:
        """(N, H, W, 3) uint8 RGB frames: for each time, the frame within the tolerance of it."""
        try:
            return np.stack([self._frame_at(float(t), where) for t in times])
        except av.error.FFmpegError as exc:
            raise ZsbrError(f"{self.path}: {where}: cannot decode ({exc})") from exc

    def _frame_at(self, t: float, where: str) -> np.ndarray:
        last = self._last
        if last is not None and abs(last.time - t) < TIMESTAMP_TOLERANCE_S:
            frame = last
        elif last is None or t < last.time or t - last.time > SEEK_AHEAD_S:
            frame = self._seek_to(t)
        else:
            frame = self._decode_to(t)
        if frame is None or abs(frame.time - t) >= TIMESTAMP_TOLERANCE_S:
            found = "the video ends before it" if frame is None else f"the nearest frame is at {frame.time:.6f} s"
            raise ZsbrError(
                f"{self.path}: {where}: no frame at {t:.6f} s ({found}; tolerance {TIMESTAMP_TOLERANCE_S} s)"
            )
        return frame.to_ndarray(format="rgb24")

    def _seek_to(self, t: float):
        """Seek to the keyframe before t and decode on to t; from the start if the seek overshot."""
        for offset in (t, 0.0):
            self.container.seek(int(offset / self.stream.time_base), stream=self.stream, backward=True)
            self._decoded = self.container.decode(self.stream)
            self._last = None
            frame = self._decode_to(t)
            overshot = frame is not None and not self._skipped and frame.time > t + TIMESTAMP_TOLERANCE_S
            if not overshot or offset == 0.0:
                return frame

    def _decode_to(self, t: float):
        """The first frame from here on at or after t - tolerance (None at the end of the video)."""
        self._skipped = 0
        for frame in self._decoded:
            if frame.time is None:
                raise ZsbrError(f"{self.path}: a frame without a presentation time")
            self._last = frame
            if frame.time > t - TIMESTAMP_TOLERANCE_S:
                return frame
            self._skipped += 1
        return None
