"""Dataset loaders: every loader yields :class:`Frame` lazily and exposes ``intrinsics``.

Entry point: :func:`open_sequence` (detects TUM / Bonn / Wild-SLAM MoCap / synthetic, Wild-SLAM
iPhone, image folders and video files). Trajectory files: :func:`read_tum_trajectory`,
:func:`write_tum_trajectory`.
"""

from mope.data.camera import PRESETS, CameraModel, ImageTransform, read_intrinsics_file
from mope.data.frame import DataError, Frame, Intrinsics
from mope.data.io import (TUM_DEPTH_SCALE, format_tum_line, read_depth, read_mask, read_rgb_u8,
                          read_tum_list, read_tum_trajectory, write_tum_trajectory)
from mope.data.sequence import (FrameSequence, open_image_folder, open_sequence, open_tum,
                                open_video)
from mope.data.tum import TUM_MAX_DIFF, associate, bonn_correct_pose, nearest_in_span

__all__ = [
    "PRESETS", "TUM_DEPTH_SCALE", "TUM_MAX_DIFF", "CameraModel", "DataError", "Frame",
    "FrameSequence", "ImageTransform", "Intrinsics", "associate", "bonn_correct_pose",
    "format_tum_line", "nearest_in_span", "open_image_folder", "open_sequence", "open_tum",
    "open_video", "read_depth", "read_intrinsics_file", "read_mask", "read_rgb_u8",
    "read_tum_list", "read_tum_trajectory", "write_tum_trajectory",
]
