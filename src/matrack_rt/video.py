"""Frame sources for ``matrack-rt track``: files keep every frame, live streams keep the newest.

- **Files** (a video file or an image folder): every frame, in order. A frame that does not
  decode is yielded as damaged (``image is None``) with the reason, so the caller can skip and
  count it; a video stops after ``max_consecutive_failures`` undecodable frames in a row.
- **Live** (a network URL, a camera index, or any source with ``live=True``): a reader thread
  reads as fast as the stream delivers and keeps only the newest frame, so a tracker slower than
  the stream always works on the latest picture and memory stays bounded; frames it never took
  are counted as dropped. When the stream stops delivering, the reader reconnects with
  exponential back-off and gives up after ``reconnect_attempts`` with a clear error.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .errors import MATrackError

LIVE_SCHEMES = ("rtsp://", "rtsps://", "rtmp://", "http://", "https://", "udp://", "tcp://", "srt://")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


class SourceError(MATrackError, OSError):
    """A source that cannot be opened, or a live stream that stopped for good."""


@dataclass(frozen=True)
class Frame:
    """One frame of a source. ``image`` is None for a damaged frame (``problem`` says why)."""

    index: int
    image: np.ndarray | None
    problem: str = ""


def is_live_source(source: str) -> bool:
    return source.lower().startswith(LIVE_SCHEMES) or (source.isdigit() and not Path(source).exists())


def _open_capture(source: str) -> cv2.VideoCapture:
    return cv2.VideoCapture(int(source)) if source.isdigit() and not Path(source).exists() else cv2.VideoCapture(source)


class FileSource:
    """Every frame of a video file or an image folder (sorted by name)."""

    live = False

    def __init__(self, source: str, max_consecutive_failures: int = 25) -> None:
        path = Path(source)
        self.source = source
        self.folder: list[Path] | None = None
        self.cap = None
        self.max_consecutive_failures = max_consecutive_failures
        self.dropped = 0
        if path.is_dir():
            self.folder = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self.folder:
                raise SourceError(f"{path} holds no .jpg/.png/.bmp images")
        elif path.is_file():
            self.cap = cv2.VideoCapture(str(path))
            if not self.cap.isOpened():
                raise SourceError(f"cannot open video {path} (not a video file OpenCV can decode)")
        else:
            raise SourceError(f"source {source!r} is neither a video file, an image folder, a camera index "
                              f"nor a stream URL ({', '.join(LIVE_SCHEMES)})")

    def __len__(self) -> int:
        if self.folder is not None:
            return len(self.folder)
        return max(int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0)

    @property
    def fps(self) -> float:
        v = self.cap.get(cv2.CAP_PROP_FPS) if self.cap is not None else 0
        return float(v) if v and v > 0 else 30.0

    def __iter__(self) -> Iterator[Frame]:
        if self.folder is not None:
            for i, p in enumerate(self.folder):
                img = cv2.imread(str(p), cv2.IMREAD_COLOR)
                yield Frame(i, img, "" if img is not None else f"cannot decode image {p.name}")
            return
        total, failures, i = len(self), 0, 0
        try:
            while True:
                ok, img = self.cap.read()
                if ok:
                    failures = 0
                    yield Frame(i, img)
                else:
                    # OpenCV answers False both at the end and on a frame that does not decode; only
                    # the frame count tells them apart (the decoder moves on to the next frame).
                    if i >= total:
                        return
                    failures += 1
                    if failures > self.max_consecutive_failures:
                        raise SourceError(f"video {self.source}: {failures} frames in a row do not decode "
                                          f"(from frame {i - failures + 1} of {total}); stopping")
                    yield Frame(i, None, f"frame {i} of {total} does not decode")
                i += 1
        finally:
            self.cap.release()


class LiveSource:
    """The newest frame of a stream or camera, read by a background thread (latest-frame policy)."""

    live = True

    def __init__(self, source: str, reconnect_attempts: int = 5, backoff_s: float = 0.5,
                 max_backoff_s: float = 8.0, read_timeout_s: float = 5.0, opener=_open_capture) -> None:
        self.source = source
        self.reconnect_attempts, self.backoff_s, self.max_backoff_s = reconnect_attempts, backoff_s, max_backoff_s
        # the longest a consumer waits for a frame: every read timing out plus every back-off
        self._max_wait_s = read_timeout_s * (reconnect_attempts + 1) + sum(
            min(backoff_s * 2 ** a, max_backoff_s) for a in range(reconnect_attempts))
        self._opener = opener
        cap = opener(source)
        if not cap.isOpened():
            raise SourceError(f"cannot open stream {source!r}")
        self._cap = cap
        self._fps = cap.get(cv2.CAP_PROP_FPS)
        self._lock = threading.Condition()
        self._latest: tuple[int, np.ndarray] | None = None
        self._read = 0          # frames the reader got from the stream
        self._taken = 0         # frames handed to the consumer
        self.reconnects = 0
        self._error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="matrack-live-reader", daemon=True)
        self._thread.start()

    def __len__(self) -> int:
        return 0  # unknown for a live stream

    @property
    def fps(self) -> float:
        return float(self._fps) if self._fps and self._fps > 0 else 30.0

    @property
    def dropped(self) -> int:
        """Frames read from the stream that the consumer never took (it was busy)."""
        with self._lock:
            pending = 1 if self._latest is not None else 0
            return max(self._read - self._taken - pending, 0)

    def _run(self) -> None:
        cap, attempt = self._cap, 0
        while not self._stop.is_set():
            ok, img = cap.read()
            if ok:
                attempt = 0
                with self._lock:
                    self._latest = (self._read, img)  # replaces a frame nobody took: bounded memory
                    self._read += 1
                    self._lock.notify_all()
                continue
            cap.release()
            if attempt >= self.reconnect_attempts:
                with self._lock:
                    self._error = (f"stream {self.source!r} stopped delivering frames; gave up after "
                                   f"{self.reconnect_attempts} reconnect attempts")
                    self._lock.notify_all()
                return
            delay = min(self.backoff_s * 2 ** attempt, self.max_backoff_s)
            attempt += 1
            if self._stop.wait(delay):
                return
            cap = self._opener(self.source)
            self.reconnects += 1
            self._cap = cap

    def __iter__(self) -> Iterator[Frame]:
        try:
            while True:
                with self._lock:
                    deadline = time.monotonic() + self._max_wait_s
                    while self._latest is None and self._error is None:
                        if not self._lock.wait(timeout=0.1) and time.monotonic() > deadline:
                            raise SourceError(f"stream {self.source!r}: no frame for too long")
                    if self._latest is None:
                        raise SourceError(self._error)
                    index, img = self._latest
                    self._latest = None
                    self._taken += 1
                yield Frame(index, img)
        finally:
            self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        self._cap.release()


def open_source(source: str, live: bool | None = None, **live_options) -> FileSource | LiveSource:
    """A :class:`LiveSource` for URLs and cameras (or ``live=True``), else a :class:`FileSource`."""
    if live is None:
        live = is_live_source(source)
    if live:
        return LiveSource(source, **live_options)
    return FileSource(source)
