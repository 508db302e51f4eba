"""ROS image messages <-> RGB arrays, with no ROS installation.

Works on any object with the fields of ``sensor_msgs/msg/Image`` (height, width, encoding,
is_bigendian, step, data) or ``sensor_msgs/msg/CompressedImage`` (format, data): rclpy's
generated classes and the `rosbags` typestore's dataclasses alike.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)

# encoding -> (channels, numpy dtype, conversion to RGB of the (H, W, C) array)
_BAYER = {"bayer_rggb8": cv2.COLOR_BayerBG2RGB, "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
          "bayer_gbrg8": cv2.COLOR_BayerGR2RGB, "bayer_grbg8": cv2.COLOR_BayerGB2RGB}
ENCODINGS = {
    "rgb8": (3, np.uint8, None), "bgr8": (3, np.uint8, cv2.COLOR_BGR2RGB),
    "rgba8": (4, np.uint8, cv2.COLOR_RGBA2RGB), "bgra8": (4, np.uint8, cv2.COLOR_BGRA2RGB),
    "mono8": (1, np.uint8, cv2.COLOR_GRAY2RGB), "8UC1": (1, np.uint8, cv2.COLOR_GRAY2RGB),
    "8UC3": (3, np.uint8, cv2.COLOR_BGR2RGB), "8UC4": (4, np.uint8, cv2.COLOR_BGRA2RGB),
    "mono16": (1, np.uint16, cv2.COLOR_GRAY2RGB), "16UC1": (1, np.uint16, cv2.COLOR_GRAY2RGB),
    "rgb16": (3, np.uint16, None), "bgr16": (3, np.uint16, cv2.COLOR_BGR2RGB),
    "yuv422": (2, np.uint8, cv2.COLOR_YUV2RGB_UYVY), "uyvy": (2, np.uint8, cv2.COLOR_YUV2RGB_UYVY),
    "yuv422_yuy2": (2, np.uint8, cv2.COLOR_YUV2RGB_YUY2), "yuyv": (2, np.uint8, cv2.COLOR_YUV2RGB_YUY2),
    **{k: (1, np.uint8, v) for k, v in _BAYER.items()},
}


class MessageError(ValueError):
    """An image message that cannot be turned into RGB pixels."""


def msgtype(msg: Any) -> str:
    """'sensor_msgs/msg/Image' for a typestore or rclpy message instance."""
    t = getattr(msg, "__msgtype__", None)
    if t:
        return str(t)
    cls = type(msg)
    module = cls.__module__.split(".")  # rclpy: sensor_msgs.msg._image
    return f"{module[0]}/msg/{cls.__name__}" if len(module) > 1 else cls.__name__


def image_to_rgb(msg: Any) -> np.ndarray:
    """(H, W, 3) RGB uint8 from a sensor_msgs/Image (rgb8, bgr8, mono8, rgba8, bgra8, 16-bit,
    YUV 4:2:2 and Bayer encodings; row padding and big-endian 16-bit handled)."""
    enc = str(msg.encoding)
    if enc not in ENCODINGS:
        raise MessageError(f"image encoding {enc!r} not supported ({', '.join(ENCODINGS)})")
    channels, dtype, code = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data.tobytes(), np.uint8)
    itemsize = np.dtype(dtype).itemsize
    row = w * channels * itemsize
    if h <= 0 or w <= 0 or step < row or len(data) < step * (h - 1) + row:
        raise MessageError(f"image {w}x{h} {enc} with step {step} needs {step * h} bytes, got {len(data)}")
    rows = np.lib.stride_tricks.as_strided(data, shape=(h, row), strides=(step, 1)) if len(data) < step * h \
        else data[: step * h].reshape(h, step)[:, :row]
    arr = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<"))
    arr = arr.reshape(h, w, channels) if channels > 1 else arr.reshape(h, w)
    if itemsize == 2:
        arr = (arr.astype(np.uint16) >> 8).astype(np.uint8)
    if code is not None:
        arr = cv2.cvtColor(arr, code)
    return np.ascontiguousarray(arr)


def compressed_to_rgb(msg: Any) -> np.ndarray:
    """(H, W, 3) RGB uint8 from a sensor_msgs/CompressedImage (JPEG or PNG)."""
    fmt = str(getattr(msg, "format", "")).lower()
    if "compresseddepth" in fmt:
        raise MessageError("compressedDepth images are depth, not colour")
    data = msg.data.tobytes() if isinstance(msg.data, np.ndarray) else bytes(msg.data)
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if arr is None:
        raise MessageError(f"cannot decode a compressed image of format {fmt!r} ({len(data)} bytes)")
    return cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)


def to_rgb(msg: Any) -> np.ndarray:
    """RGB pixels of an Image or CompressedImage message."""
    if hasattr(msg, "encoding"):
        return image_to_rgb(msg)
    if hasattr(msg, "format"):
        return compressed_to_rgb(msg)
    raise MessageError(f"not an image message: {type(msg).__name__}")


def rgb_to_image_fields(rgb: np.ndarray, encoding: str = "rgb8") -> dict[str, Any]:
    """The fields of a sensor_msgs/Image holding ``rgb`` (rgb8, bgr8 or mono8)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if encoding == "bgr8":
        arr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    elif encoding == "mono8":
        arr = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    elif encoding == "rgb8":
        arr = rgb
    else:
        raise MessageError(f"can only write rgb8, bgr8 or mono8, not {encoding!r}")
    h, w = arr.shape[:2]
    channels = 1 if arr.ndim == 2 else arr.shape[2]
    return {"height": h, "width": w, "encoding": encoding, "is_bigendian": 0, "step": w * channels,
            "data": np.ascontiguousarray(arr).reshape(-1)}


def typestore(distro: str = "ros2_humble"):
    """The `rosbags` typestore with the real ROS 2 message definitions of ``distro``."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores(distro))


def make_image(store, rgb: np.ndarray, encoding: str = "rgb8", stamp_ns: int = 0, frame_id: str = "camera"):
    """A typestore sensor_msgs/msg/Image of ``rgb`` (for bags and tests)."""
    t = store.types
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
                                      frame_id=frame_id)
    return t[IMAGE](header=header, **rgb_to_image_fields(rgb, encoding))


def make_compressed(store, rgb: np.ndarray, fmt: str = "jpeg", stamp_ns: int = 0, frame_id: str = "camera"):
    """A typestore sensor_msgs/msg/CompressedImage of ``rgb``."""
    t = store.types
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))
    if not ok:
        raise MessageError("cannot encode the image")
    header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
                                      frame_id=frame_id)
    return t[COMPRESSED_IMAGE](header=header, format=fmt, data=buf.reshape(-1))
