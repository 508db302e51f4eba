"""Robot recordings as context videos: any video file, a rosbag2 (MCAP or sqlite3), a LeRobotDataset v3.

    frames = read_frames("walk.mp4")
    frames = read_frames("bag_folder_or_file.mcap", topic="/camera/image_raw")
    frames = read_frames("lerobot_dataset/", camera="observation.images.front", episode=0)

Every reader returns (N, H, W, 3) RGB uint8 frames; failures are one-line `RecordingError`s.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


class RecordingError(ValueError):
    """A recording that cannot be read as a context video."""


ROSBAG_SUFFIXES = (".mcap", ".db3")


def recording_kind(path: str | os.PathLike) -> str:
    """"rosbag2", "lerobot" or "video" for a path."""
    p = Path(path)
    if p.is_file() and p.suffix.lower() in ROSBAG_SUFFIXES:
        return "rosbag2"
    if p.is_dir():
        if (p / "metadata.yaml").is_file() or any(p.glob("*.mcap")) or any(p.glob("*.db3")):
            return "rosbag2"
        if (p / "meta" / "info.json").is_file():
            return "lerobot"
    return "video"


def is_recording(path) -> bool:
    """A path that `read_frames` reads but `nolo.data.video.read_video` does not."""
    return isinstance(path, (str, os.PathLike)) and Path(path).exists() and recording_kind(path) != "video"


def recording_labels_path(path: str | os.PathLike, name: str | None = None, *, topic: str | None = None,
                          camera: str | None = None, episode: int | None = None) -> Path:
    """Where `nolo label` writes a recording's labels: beside it, like a video file's
    (walk_bag.labels.json), with the chosen topic / camera / episode in the name when one is given
    (walk_bag.camera_image_raw.labels.json, ds.front.episode003.labels.json)."""
    import re

    from nolo.labeling.api import video_labels_path

    base = video_labels_path(Path(path), name)
    tags = [re.sub(r"[^A-Za-z0-9]+", "_", str(t)).strip("_") for t in (topic, camera) if t]
    if episode is not None:
        tags.append(f"episode{int(episode):03d}")
    if not tags:
        return base
    stem = base.name[: -len(".labels.json")]
    return base.with_name(f"{stem}.{'.'.join(tags)}.labels.json")


def read_frames(path: str | os.PathLike, *, topic: str | None = None, camera: str | None = None,
                episode: int | None = None) -> np.ndarray:
    """(N, H, W, 3) uint8 frames of a video file, a rosbag2 (``topic``: the image topic, needed only
    when the bag has several) or a LeRobotDataset v3 folder (``camera``, ``episode``: default the
    only camera / episode 0)."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"no such recording: {p}")
    kind = recording_kind(p)
    if kind == "rosbag2":
        from nolo.data.rosbag import read_rosbag_frames

        return read_rosbag_frames(p, topic=topic)
    if kind == "lerobot":
        from nolo.data.lerobot import read_lerobot_frames

        return read_lerobot_frames(p, camera=camera, episode=episode)
    from nolo.data.video import VideoError, read_video

    try:
        return read_video(p)
    except VideoError as exc:
        raise RecordingError(str(exc)) from None
