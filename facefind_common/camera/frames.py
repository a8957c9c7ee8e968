"""The bridge's video: a grabber thread that keeps only the newest frame, and the wait for a fresh one.

cv2.VideoCapture buffers: read after a move, an MJPEG stream hands back 14-18 frames from before the move
(bench/visca_latency.py). So one thread reads all the time and keeps the newest frame with a counter and
its arrival time; the control loop asks for "a frame that arrived after the move completed".

A video can fail in two ways the bridge must notice (it then aborts the episode instead of learning from a
stale picture): no new frame within a timeout (stream stalled or gone: the grabber reopens it by itself),
or frames that keep coming but do not change (a frozen encoder: the same pixels, frame after frame, after
the camera moved). A real sensor never gives two identical frames; a rendered scene can (an emulated camera
that stands still), so "identical" is only checked against the frame from before a move.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

log = logging.getLogger(__name__)


class VideoError(Exception):
    """Base of the video failures that end an episode as aborted."""


class NoFrame(VideoError, TimeoutError):
    """No new frame arrived within the timeout."""


class FrozenVideo(VideoError):
    """Frames keep arriving but show exactly the picture from before a move."""


@dataclass(frozen=True)
class GrabberConfig:
    open_timeout_s: float = 5.0  # FFmpeg: connect / open
    read_timeout_s: float = 3.0  # FFmpeg: a read that gets nothing this long fails (then we reopen)
    reopen_backoff_s: float = 0.2  # first pause between failed opens, doubling up to reopen_backoff_max_s
    reopen_backoff_max_s: float = 2.0


@dataclass(eq=False)
class Frame:
    """One decoded frame: RGB pixels, its number in the grabber's stream and when it arrived (monotonic)."""

    rgb: np.ndarray
    index: int
    t: float

    @cached_property
    def digest(self) -> bytes:
        """Hash of the pixels: equal digests are identical frames (cheaper to keep than the pixels)."""
        return hashlib.blake2b(np.ascontiguousarray(self.rgb).data, digest_size=16).digest()


def parse_source(source: str | int) -> str | int:
    """'0' or 0 -> device index 0; anything else (a V4L2 path, rtsp://, http://...) stays a string."""
    if isinstance(source, int):
        return source
    return int(source) if source.strip().isdigit() else source


def open_capture(source: str | int, config: GrabberConfig = GrabberConfig()) -> cv2.VideoCapture:
    """A cv2.VideoCapture for a device index, a V4L2 path or a URL; raises NoFrame if it does not open."""
    src = parse_source(source)
    params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(config.open_timeout_s * 1000),
              cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(config.read_timeout_s * 1000)]
    if isinstance(src, int) or src.startswith("/dev/"):
        cap = cv2.VideoCapture(src, cv2.CAP_ANY)  # V4L2 takes no FFmpeg timeouts
    else:
        cap = cv2.VideoCapture(src, cv2.CAP_FFMPEG, params)
    if not cap.isOpened():
        cap.release()
        raise NoFrame(f"cannot open video {source!r}")
    cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # honoured by V4L2 (fewer stale frames); FFmpeg ignores it
    return cap


class Grabber:
    """Reads `source` on its own thread, keeping only the newest Frame. Reopens the stream when it fails."""

    def __init__(self, source: str | int, config: GrabberConfig = GrabberConfig()):
        self.source, self.config = source, config
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._count = 0
        self._running = True
        self._reopen = threading.Event()
        self.opens = 0
        self.open_failures = 0
        self.read_failures = 0
        self._thread = threading.Thread(target=self._loop, name="video-grabber", daemon=True)
        self._thread.start()

    # -- the reader thread ---------------------------------------------------------------------------------
    def _loop(self) -> None:
        cap: cv2.VideoCapture | None = None
        backoff = self.config.reopen_backoff_s
        try:
            while self._running:
                if self._reopen.is_set() and cap is not None:
                    cap.release()
                    cap = None
                if cap is None:
                    self._reopen.clear()
                    try:
                        cap = open_capture(self.source, self.config)
                        self.opens += 1
                    except NoFrame as e:
                        self.open_failures += 1
                        log.warning("%s; retrying in %.1f s", e, backoff)
                        backoff = self._pause(backoff)
                        continue
                ok, bgr = cap.read()
                if not ok:  # stream ended or stalled past read_timeout_s: reopen, after a pause
                    self.read_failures += 1
                    log.warning("video %s: read failed, reopening in %.1f s", self.source, backoff)
                    cap.release()
                    cap = None
                    backoff = self._pause(backoff)
                    continue
                backoff = self.config.reopen_backoff_s
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                with self._cond:
                    self._count += 1
                    self._latest = Frame(rgb, self._count, time.monotonic())
                    self._cond.notify_all()
        finally:
            if cap is not None:
                cap.release()

    def _pause(self, backoff: float) -> float:
        """Wait `backoff` (or until close()); returns the next, doubled, backoff."""
        with self._cond:
            self._cond.wait_for(lambda: not self._running, backoff)
        return min(2 * backoff, self.config.reopen_backoff_max_s)

    # -- the control loop's side ---------------------------------------------------------------------------
    @property
    def count(self) -> int:
        return self._count

    def latest(self) -> Frame | None:
        with self._cond:
            return self._latest

    def next_frame(self, after_index: int, timeout: float, not_before: float = 0.0) -> Frame:
        """The newest frame numbered above `after_index` that arrived at or after `not_before`."""
        deadline = time.monotonic() + timeout
        with self._cond:
            def ready() -> bool:
                f = self._latest
                return f is not None and f.index > after_index and f.t >= not_before

            while not ready():
                left = deadline - time.monotonic()
                if left <= 0 or not self._running:
                    raise NoFrame(f"no new frame from {self.source!r} within {timeout:.1f} s")
                self._cond.wait(left)
            return self._latest

    def reopen(self) -> None:
        """Ask the reader to close and reopen the stream (a frozen or stalled source)."""
        self._reopen.set()

    def close(self) -> None:
        with self._cond:
            self._running = False
            self._cond.notify_all()
        # A read blocks at most read_timeout_s; the thread releases the capture itself (never from here,
        # which could free FFmpeg's context under a read in progress).
        self._thread.join(self.config.read_timeout_s + 1.0)


@dataclass(frozen=True)
class FreshConfig:
    """How the bridge decides that a frame shows the pose the camera just reached.

    A frame that arrives after the completion may have been captured before it: the emulator renders the
    pose at the start of a frame and FFmpeg delivers it a frame or so later (a real camera adds its
    encoder's latency). Measured on the emulator at time scale 1 (grid moves, 30 fps, pose stamps or
    reference renders): the 1st frame after the completion showed an old pose in 7 of 38 moves (test
    pattern) and 23 of 29 (pybullet scene, 390x240), the 2nd in 1 of 38 and 2 of 29, the 3rd in none.
    """

    settle_s: float = 0.0  # frames count only if they arrive this long after the completion (video latency)
    skip_frames: int = 2  # the first this many of those are thrown away: the 3rd is used
    freeze_frames: int = 10  # this many more frames identical to the pre-move frame = frozen video
    timeout_s: float = 3.0  # no usable frame within this of the completion = NoFrame


@dataclass(frozen=True)
class Fresh:
    frame: Frame
    frames_waited: int  # frames that arrived after the completion up to and including this one
    wait_s: float  # completion -> this frame


def fresh_frame(grabber: Grabber, completed_at: float, before: Frame | None, config: FreshConfig) -> Fresh:
    """The first usable frame after a move that completed at `completed_at` (monotonic time).

    `before`: the frame from before the move, or None if the camera did not move (no freeze check then).
    Raises NoFrame or FrozenVideo.
    """
    deadline = completed_at + config.timeout_s

    def wait(after_index: int, not_before: float = 0.0) -> Frame:
        left = deadline - time.monotonic()
        if left <= 0:
            raise NoFrame(f"no fresh frame within {config.timeout_s:.1f} s of the move's completion")
        return grabber.next_frame(after_index, left, not_before)

    first = wait(-1, completed_at + config.settle_s)
    frame = first if config.skip_frames == 0 else wait(first.index + config.skip_frames - 1)
    while before is not None and frame.digest == before.digest:
        if frame.index - first.index + 1 >= config.skip_frames + config.freeze_frames:
            raise FrozenVideo(f"{frame.index - first.index + 1} frames after the move are identical to the "
                              "one before it")
        frame = wait(frame.index)
    return Fresh(frame, frame.index - first.index + 1, frame.t - completed_at)
