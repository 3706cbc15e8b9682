"""Stage: video. Streams tracked as they come: frames from a video file, a folder or glob of images, or a live
camera (:class:`FrameSource`), each through extraction and a warm-started tracker step (:func:`track`, one
:class:`TrackedFrame` per frame), optionally smoothed by a constant-velocity Kalman filter on the coefficients
(:class:`SmoothConfig`, :class:`CoefficientFilter`), written line by line (:class:`LineWriter`,
:func:`tracked_to_file`: JSON Lines or CSV), counted (:class:`StreamStats`, :func:`tip_jitter_mm`) and drawn as an
overlay video (:class:`OverlayVideo`)."""

from ._filter import CoefficientFilter, SmoothConfig
from ._outputs import TRACK_CSV_COLUMNS, LineWriter, OverlayVideo, StreamStats, tip_jitter_mm, tracked_to_file
from ._sources import FrameSource, VideoFrame
from ._track import STREAM_STATUSES, TrackedFrame, track

__all__ = ["STREAM_STATUSES", "TRACK_CSV_COLUMNS", "CoefficientFilter", "FrameSource", "LineWriter", "OverlayVideo",
           "SmoothConfig", "StreamStats", "TrackedFrame", "VideoFrame", "tip_jitter_mm", "track",
           "tracked_to_file"]
