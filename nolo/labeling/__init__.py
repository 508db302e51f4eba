"""Pseudo action labeling: recover MOVE_FORWARD / TURN_LEFT / TURN_RIGHT from a video's pixels.

See docs/labeling.md for the decision rule and the calibration.
"""

from nolo.labeling.api import (
    DEFAULT_BACKEND,
    CalibrationError,
    CalibrationWarning,
    LabelingError,
    MixedFrameSizeError,
    UnreadableVideoError,
    VideoTooShortError,
    backend_names,
    default_label_name,
    label_dataset,
    label_path,
    label_scene,
    label_video,
    label_video_file,
    labels_valid,
    make_scorer,
    static_pairs,
    video_labels_path,
)
from nolo.labeling.flow import (
    DISBackend,
    FarnebackBackend,
    FlowBackend,
    RAFTBackend,
    available_backends,
    get_backend,
    load_state_dict,
    register_backend,
)
from nolo.labeling.matching import MatchScorer

__all__ = [
    "DEFAULT_BACKEND",
    "DISBackend",
    "FarnebackBackend",
    "FlowBackend",
    "CalibrationError",
    "CalibrationWarning",
    "LabelingError",
    "MatchScorer",
    "MixedFrameSizeError",
    "RAFTBackend",
    "UnreadableVideoError",
    "VideoTooShortError",
    "available_backends",
    "backend_names",
    "default_label_name",
    "get_backend",
    "label_dataset",
    "label_path",
    "label_scene",
    "label_video",
    "label_video_file",
    "labels_valid",
    "load_state_dict",
    "make_scorer",
    "static_pairs",
    "register_backend",
    "video_labels_path",
]
