"""A rosbag2 recording (MCAP or sqlite3) as a context video, read with `rosbags` (no ROS needed).

    frames = read_rosbag_frames("walk_bag/")                         # the only image topic
    frames = read_rosbag_frames("walk.mcap", topic="/camera/color/image_raw")
    write_rosbag("out_bag", frames, topic="/camera/image_raw", storage="mcap")   # tests, demos

``sensor_msgs/msg/Image`` and ``sensor_msgs/msg/CompressedImage`` topics are read, in
timestamp order; message definitions come from the bag (MCAP) or the ROS 2 typestore.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nolo.data.recordings import RecordingError
from nolo.integrations.ros_messages import (
    IMAGE,
    IMAGE_TYPES,
    MessageError,
    make_compressed,
    make_image,
    to_rgb,
    typestore,
)


def _bag_paths(path: Path) -> list[Path]:
    """What AnyReader opens: a bag folder, or a lone .mcap file; a .db3 inside its bag folder."""
    if path.is_file():
        if path.suffix.lower() == ".db3" or (path.parent / "metadata.yaml").is_file():
            if not (path.parent / "metadata.yaml").is_file():
                raise RecordingError(f"{path}: a sqlite3 bag needs its folder with metadata.yaml; pass the folder")
            return [path.parent]
        return [path]
    return [path]


def image_topics(path: str | os.PathLike) -> dict[str, tuple[str, int]]:
    """{topic: (message type, message count)} of the image topics of a bag."""
    from rosbags.highlevel import AnyReader

    with _open(Path(path), AnyReader) as reader:
        return {c.topic: (c.msgtype, c.msgcount) for c in reader.connections if c.msgtype in IMAGE_TYPES}


def _open(path: Path, cls):
    if not path.exists():
        raise RecordingError(f"no such rosbag2: {path}")
    try:
        reader = cls(_bag_paths(path), default_typestore=typestore())
        reader.open()
    except RecordingError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own error types
        raise RecordingError(f"cannot read rosbag2 {path}: {type(exc).__name__}: {exc}") from None

    class _Ctx:
        def __enter__(self):
            return reader

        def __exit__(self, *exc):
            reader.close()

    return _Ctx()


def read_rosbag_frames(path: str | os.PathLike, topic: str | None = None, max_frames: int | None = None) -> np.ndarray:
    """(N, H, W, 3) RGB uint8 frames of one image topic of a rosbag2 (MCAP or sqlite3)."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    with _open(path, AnyReader) as reader:
        images = [c for c in reader.connections if c.msgtype in IMAGE_TYPES]
        if topic is not None:
            chosen = [c for c in images if c.topic == topic]
            if not chosen:
                names = ", ".join(sorted({c.topic for c in images})) or "none"
                raise RecordingError(f"{path}: no image topic {topic!r} (image topics: {names})")
        else:
            chosen = images
            if len({c.topic for c in chosen}) > 1:
                raise RecordingError(f"{path} has several image topics; pick one with --topic: "
                                     + ", ".join(sorted({c.topic for c in chosen})))
            if not chosen:
                raise RecordingError(f"{path} has no sensor_msgs/Image or CompressedImage topic")
        frames = []
        for conn, _, raw in reader.messages(connections=chosen):
            try:
                frames.append(to_rgb(reader.deserialize(raw, conn.msgtype)))
            except MessageError as exc:
                raise RecordingError(f"{path} {conn.topic} message {len(frames)}: {exc}") from None
            if max_frames and len(frames) >= max_frames:
                break
    if len({f.shape for f in frames}) > 1:
        raise RecordingError(f"{path}: the images of {chosen[0].topic} change size")
    if not frames:
        raise RecordingError(f"{path}: topic {chosen[0].topic} has no messages")
    return np.stack(frames)


def write_rosbag(path: str | os.PathLike, frames, topic: str = "/camera/image_raw", storage: str = "mcap",
                 encoding: str = "rgb8", compressed: bool = False, fps: float = 30.0, extra_topics=()) -> Path:
    """Write RGB frames as a rosbag2 folder (``storage``: mcap or sqlite3) of sensor_msgs/Image
    (``encoding`` rgb8 / bgr8 / mono8) or CompressedImage (``compressed``) messages."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}.get(storage)
    if plugin is None:
        raise ValueError(f"storage must be mcap or sqlite3, got {storage!r}")
    store = typestore()
    path = Path(path)
    msgtype = "sensor_msgs/msg/CompressedImage" if compressed else IMAGE
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conn = writer.add_connection(topic, msgtype, typestore=store)
        others = [writer.add_connection(t, IMAGE, typestore=store) for t in extra_topics]
        for i, f in enumerate(frames):
            stamp = int(i * 1e9 / fps)
            msg = make_compressed(store, f, stamp_ns=stamp) if compressed else make_image(store, f, encoding, stamp)
            writer.write(conn, stamp, store.serialize_cdr(msg, msgtype))
            for o in others:
                writer.write(o, stamp, store.serialize_cdr(make_image(store, f[::2, ::2], "rgb8", stamp), IMAGE))
    return path
