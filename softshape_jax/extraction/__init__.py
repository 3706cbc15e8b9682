"""Stage: extraction. Images (and segmentation masks) to what the solver measures: the arm's region and outline,
and the markers' left/right edge points (OpenCV, numpy in and out; nothing here is traced)."""

from ._extract import FRAME_STATUSES, ExtractConfig, Extraction, FrameExtraction, extract, extract_frame, read_image
from ._overlay import draw_overlay, write_png

__all__ = ["FRAME_STATUSES", "ExtractConfig", "Extraction", "FrameExtraction", "draw_overlay", "extract",
           "extract_frame", "read_image", "write_png"]
