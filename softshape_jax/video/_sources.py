"""Where frames come from: a video file (anything OpenCV's ``VideoCapture`` decodes), a folder or glob of images,
or a live camera by its index; numpy in and out, nothing traced."""

from __future__ import annotations

import glob
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from .._errors import InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
"""The files a folder of frames is read for (case-insensitive)."""
DEFAULT_FPS = 30.0
"""The frame rate of a folder of images, and of a video whose file does not say."""
LIVE_READ_RETRIES = 30
"""Reads in a row a live camera may fail (dropped frames) before the stream counts as ended."""


class VideoFrame(NamedTuple):
    """One frame of a source.

    Attributes:
        index: the frame's index from 0 (a dropped live frame keeps its index: the next frame's is one more).
        time_s: when it was taken: ``index / fps`` for a file or images, seconds since the first read for a live
            camera.
        captured: ``time.perf_counter()`` when it was read (the start of its latency).
        image: ``(H, W, 3)`` BGR (or ``(H, W)`` grey) uint8, or None where it could not be read.
        note: why there is no image (empty otherwise).
    """

    index: int
    time_s: float
    captured: float
    image: np.ndarray | None
    note: str


class FrameSource:
    """The frames of a video file, an image folder or glob, or a live camera, in order (an iterable of
    :class:`VideoFrame`; use it as a context manager, or :meth:`close` it, to release a capture).

    Args:
        source: a video file, a folder of images (``IMAGE_SUFFIXES``, in natural order of their names), a glob
            pattern (``frames/*.png``), or an ``int`` camera index (live).
        fps: the frame rate of a folder or glob (default ``DEFAULT_FPS``); a video's own rate otherwise.
        grey: decode frames as single-channel images.

    Attributes:
        name: the source as given.
        live: whether it is a camera (an unbounded stream whose unread frames are dropped, not queued).
        fps: frames per second (a live camera's as it reports it, or ``DEFAULT_FPS``).
        total: the number of frames, or None where unknown (a live camera).
        size: ``(width, height)`` of its frames where known before reading, else None.
        dropped: frames the source failed to deliver so far.
    """

    def __init__(self, source: str | Path | int, *, fps: float | None = None, grey: bool = False):
        self.name = str(source)
        self.live = isinstance(source, int)
        self._grey = grey
        self._capture = None
        self._files: list[Path] = []
        self.dropped = 0
        if self.live:
            self._capture = cv2.VideoCapture(source)
            if not self._capture.isOpened():
                raise InputError(f"cannot open camera {source} (is it connected, and not in use?)",
                                 key="--camera")
            self.fps = float(self._capture.get(cv2.CAP_PROP_FPS)) or DEFAULT_FPS
            self.total = None
        elif Path(source).is_dir() or glob.has_magic(str(source)):
            self._files = _image_files(source)
            if not self._files:
                raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) match {source}", file=str(source))
            self.fps, self.total = float(fps or DEFAULT_FPS), len(self._files)
        elif Path(source).is_file():
            self._capture = cv2.VideoCapture(str(source))
            if not self._capture.isOpened():
                raise InputError("OpenCV cannot decode this file as a video", file=str(source))
            self.fps = float(fps or self._capture.get(cv2.CAP_PROP_FPS) or DEFAULT_FPS)
            count = int(self._capture.get(cv2.CAP_PROP_FRAME_COUNT))
            self.total = count if count > 0 else None
        else:
            raise InputError("no such video file, image folder or glob", file=str(source))
        width = int(self._capture.get(cv2.CAP_PROP_FRAME_WIDTH)) if self._capture is not None else 0
        height = int(self._capture.get(cv2.CAP_PROP_FRAME_HEIGHT)) if self._capture is not None else 0
        self.size = (width, height) if width and height else None

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Release the capture (a file's or camera's); the source yields no more frames."""
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def __iter__(self) -> Iterator[VideoFrame]:
        if self._files:
            yield from self._from_files()
        else:
            yield from self._from_capture()

    def _from_files(self) -> Iterator[VideoFrame]:
        for index, path in enumerate(self._files):
            captured = time.perf_counter()
            image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if self._grey else cv2.IMREAD_COLOR)
            if image is None:
                self.dropped += 1
            yield VideoFrame(index, index / self.fps, captured, image, "" if image is not None else
                             f"cannot read {path}")

    def _from_capture(self) -> Iterator[VideoFrame]:
        index, failures, started = 0, 0, time.perf_counter()
        while self._capture is not None:
            ok, image = self._capture.read()
            captured = time.perf_counter()
            if not ok:
                if not self.live:
                    return  # (the end of a file)
                failures += 1
                self.dropped += 1
                if failures > LIVE_READ_RETRIES:
                    return
                index += 1
                continue
            failures = 0
            if self._grey and image.ndim == 3:
                image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            yield VideoFrame(index, captured - started if self.live else index / self.fps, captured, image, "")
            index += 1


def _image_files(source: str | Path) -> list[Path]:
    """A folder's images or a glob's matches, in natural order of their names (``frame2`` before ``frame10``)."""
    paths = Path(source).iterdir() if Path(source).is_dir() else map(Path, glob.glob(str(source)))
    found = [p for p in paths if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(found, key=lambda p: [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", p.name)])
