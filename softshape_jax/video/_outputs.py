"""What a tracked stream writes as it goes: one JSON object per line (JSON Lines) or one CSV row per frame, and an
overlay video; each line is written whole by one system call, so a stream stopped at any point (Ctrl-C, a kill)
leaves only complete lines."""

from __future__ import annotations

import csv
import io
import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np

from .._errors import InputError
from ..extraction import draw_overlay
from ..io import tip_cells
from ._track import TrackedFrame

TRACK_CSV_COLUMNS = ("frame", "time_s", "status", "converged", "latency_ms", "markers_found", "tip_x_mm",
                     "tip_y_mm", "tip_z_mm", "tangent_x", "tangent_y", "tangent_z", "tip_sigma_mm")
"""The leading columns of a tracked stream's CSV; the coefficients ``a0``, ``a1``, ... follow."""
OVERLAY_FOURCC = "mp4v"
"""The overlay video's codec (MPEG-4 Part 2, which every OpenCV build writes and every player reads)."""


class LineWriter:
    """Frames as lines of ``path`` (``"-"``: standard output): JSON Lines (``fmt="jsonl"``) or CSV
    (``"csv"``, a header, then ``TRACK_CSV_COLUMNS`` and the coefficients); each line is written and flushed as
    its frame comes."""

    def __init__(self, path: str | Path, fmt: str = "jsonl"):
        if fmt not in ("jsonl", "csv"):
            raise InputError(f"the format is jsonl or csv, not {fmt!r}", key="format")
        self.format = fmt
        self._stdout = str(path) == "-"
        self._fd = sys.stdout.fileno() if self._stdout else os.open(
            path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_BINARY", 0), 0o644)
        self._header = fmt == "csv"
        self.lines = 0

    def write(self, frame: TrackedFrame) -> None:
        """One frame's line."""
        if self.format == "jsonl":
            line = json.dumps(frame.as_json(), allow_nan=False) + "\n"
        else:
            record = frame.as_json()
            coefficients = record["coefficients"] or [None] * len(frame.coefficients)
            line = ""
            if self._header:
                line = _csv_line([*TRACK_CSV_COLUMNS, *(f"a{i}" for i in range(len(frame.coefficients)))])
                self._header = False
            line += _csv_line([record["frame"], record["time_s"], record["status"], record["converged"],
                               record["latency_ms"], record["markers_found"],
                               *tip_cells(record["tip_pose"], record["tip_cov_mm2"]), *coefficients])
        data = line.encode()
        while data:  # (one call writes it whole on a regular file; a pipe may take it in parts)
            data = data[os.write(self._fd, data):]
        self.lines += 1

    def close(self) -> None:
        if not self._stdout and self._fd is not None:
            os.close(self._fd)
        self._fd = None


def _csv_line(cells: list) -> str:
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerow(["" if cell is None else cell for cell in cells])
    return out.getvalue()


class OverlayVideo:
    """The tracked frames drawn over their images (the first camera's; several cameras side by side): the
    detected outline, the markers found, the estimate's envelope and a caption with its status, as a video at
    the input's rate (``OVERLAY_FOURCC``). :meth:`close` finishes the file (a stream ended by Ctrl-C is closed
    too, and plays)."""

    def __init__(self, path: str | Path, fps: float, sizes: list[tuple[int, int]]):
        self.path = Path(path)
        self._height = sizes[0][1]
        width = sum(round(w * self._height / h) for w, h in sizes)
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*OVERLAY_FOURCC), fps,
                                       (width, self._height))
        if not self._writer.isOpened():
            raise OSError(f"OpenCV cannot write a video to {self.path}")
        self._sizes = sizes
        self.frames = 0

    def write(self, frame: TrackedFrame) -> None:
        """One frame, drawn over its images."""
        pictures = []
        for v, (image, size) in enumerate(zip(frame.images, self._sizes, strict=True)):
            if image is not None and (image.shape[1], image.shape[0]) != size:
                image = None  # (a wrong-size frame: drawn as a dark canvas with its status)
            edges = frame.edges[v]
            caption = f"{frame.frame}  {frame.status}  {frame.latency_ms:.0f} ms" if v == 0 else ""
            picture = draw_overlay(image, size, outline=frame.outlines[v], edges=np.nan_to_num(edges),
                                   found=np.all(np.isfinite(edges), axis=-1),
                                   envelope=None if frame.envelope is None else frame.envelope[v], caption=caption)
            if picture.shape[0] != self._height:
                picture = cv2.resize(picture, (round(size[0] * self._height / size[1]), self._height))
            pictures.append(picture)
        self._writer.write(np.hstack(pictures) if len(pictures) > 1 else pictures[0])
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None


def tracked_to_file(frames: Iterator[TrackedFrame], path: str | Path, fmt: str = "jsonl", *,
                    each: Callable[[TrackedFrame], None] | None = None, keep: bool = True,
                    stats: StreamStats | None = None) -> tuple[list[TrackedFrame], StreamStats]:
    """Write every frame of ``frames`` (what :func:`~softshape_jax.video.track` gives) as a line of ``path``
    (:class:`LineWriter`) as it comes, counting it in ``stats`` (a new :class:`StreamStats` unless given: a caller
    that must report after Ctrl-C holds its own) and handing it to ``each``; the stream and the file are closed
    however it ends. Returns the frames (none unless ``keep``: a live stream need not be held) and the counts."""
    writer, kept = None, []
    stats = StreamStats() if stats is None else stats
    try:
        writer = LineWriter(path, fmt)
        for frame in frames:
            writer.write(frame)
            stats.add(frame)
            if each is not None:
                each(frame)
            if keep:
                kept.append(frame)
    finally:
        frames.close()
        if writer is not None:
            writer.close()
    return kept, stats


class StreamStats:
    """What a stream did, frame by frame as it comes (:meth:`add`): how many frames had each status, their
    latencies, and when each arrived (the rate after the first frame)."""

    def __init__(self):
        self.latencies_ms: list[float] = []
        self.arrivals: list[float] = []
        self.statuses: dict[str, int] = {}

    def add(self, frame: TrackedFrame) -> None:
        self.latencies_ms.append(frame.latency_ms)
        self.arrivals.append(time.perf_counter())
        self.statuses[frame.status] = self.statuses.get(frame.status, 0) + 1

    @property
    def frames_per_s(self) -> float:
        """Frames per second after the first (NaN for fewer than two frames)."""
        elapsed = self.arrivals[-1] - self.arrivals[0] if len(self.arrivals) > 1 else 0.0
        return (len(self.arrivals) - 1) / elapsed if elapsed > 0 else float("nan")

    def latency_ms(self, percentile: float) -> float:
        return float(np.percentile(self.latencies_ms, percentile))

    def summary(self, dropped: int = 0) -> str:
        """One line: frames, rate, latency p50 / p99, dropped frames, the statuses."""
        count = len(self.latencies_ms)
        return (f"tracked {count} frame{'s' * (count != 1)} ({self.frames_per_s:.1f} frames/s after the first; "
                f"latency p50 {self.latency_ms(50):.1f} ms, p99 {self.latency_ms(99):.1f} ms; dropped {dropped}): "
                + ", ".join(f"{n} {status}" for status, n in sorted(self.statuses.items())))


def tip_jitter_mm(tips: np.ndarray, reported: np.ndarray) -> float:
    """The jitter of a tracked tip: the RMS of its second difference ``|p[k+1] - 2 p[k] + p[k-1]|`` (mm) over every
    three consecutive reported frames (``tips (F, 3)``, ``reported (F,)``)."""
    three = reported[2:] & reported[1:-1] & reported[:-2]
    second = tips[2:] - 2 * tips[1:-1] + tips[:-2]
    return float(np.sqrt(np.mean(np.sum(second[three] ** 2, axis=1))))
