"""Stage: extraction. Images (and segmentation masks) to what the solver measures: the arm's region and outline,
and the markers' left/right edge points (OpenCV, numpy in and out; nothing here is traced)."""

from ._centreline import CENTRE_LINE_POINTS, CentreLine, centre_line
from ._extract import (
                       FRAME_STATUSES,
                       ExtractConfig,
                       Extraction,
                       FrameExtraction,
                       extract,
                       extract_frame,
                       read_image,
                       region_outline,
)
from ._overlay import draw_overlay, write_png
from ._segment import largest_or_nearest_region, segment_arm

__all__ = ["CENTRE_LINE_POINTS", "FRAME_STATUSES", "CentreLine", "ExtractConfig", "Extraction", "FrameExtraction",
           "centre_line", "draw_overlay", "extract", "extract_frame", "largest_or_nearest_region", "read_image",
           "region_outline", "segment_arm", "write_png"]
