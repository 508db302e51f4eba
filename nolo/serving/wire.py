"""The wire format shared by `nolo serve` and `nolo.client.PolicyClient`: msgpack maps, never pickle.

A typed array travels as the map ``{"dtype": "uint8", "shape": [H, W, 3], "bytes": <raw C-order
bytes>}`` (little-endian numeric dtypes only: no object arrays, nothing executable). An image is
either PNG/JPEG bytes or a typed uint8 array (H, W, 3) / (H, W) / (H, W, 4). A context video is
either the bytes of a video file (any container FFmpeg reads), a list of images, or one typed
uint8 array (N, H, W, 3). The message schemas are in docs/serving.md.
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

import msgpack
import numpy as np

ALLOWED_DTYPES = ("uint8", "int8", "uint16", "int16", "int32", "int64", "float16", "float32", "float64", "bool")
MAX_IMAGE_PIXELS = 4096 * 4096
MAX_CONTEXT_FRAMES = 20_000


class WireError(ValueError):
    """A message that does not follow the protocol (answered with an error reply)."""


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError("messages must be binary msgpack frames, got text")
    try:
        # strict_map_key=False would allow non-string keys; keep string keys only
        return msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise WireError(f"not a msgpack message: {type(exc).__name__}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - truncated data raises OutOfData and friends
        raise WireError(f"not a msgpack message: {type(exc).__name__}") from None


def encode_array(arr: np.ndarray) -> dict[str, Any]:
    arr = np.ascontiguousarray(arr)
    if arr.dtype.name not in ALLOWED_DTYPES:
        raise ValueError(f"cannot send arrays of dtype {arr.dtype}")
    return {"dtype": arr.dtype.name, "shape": list(arr.shape), "bytes": arr.astype(arr.dtype.newbyteorder("<")).tobytes()}


def is_array(obj: Any) -> bool:
    return isinstance(obj, dict) and {"dtype", "shape", "bytes"} <= set(obj)


def decode_array(obj: Any, what: str = "array") -> np.ndarray:
    if not is_array(obj):
        raise WireError(f"{what} must be a typed array {{dtype, shape, bytes}}")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["bytes"]
    if dtype not in ALLOWED_DTYPES:
        raise WireError(f"{what}: dtype {dtype!r} not allowed ({', '.join(ALLOWED_DTYPES)})")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape) or len(shape) > 5:
        raise WireError(f"{what}: shape must be a list of at most 5 non-negative ints, got {shape!r}")
    if not isinstance(data, bytes):
        raise WireError(f"{what}: bytes must be binary")
    dt = np.dtype(dtype).newbyteorder("<")
    expected = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if expected != len(data):
        raise WireError(f"{what}: shape {shape} x {dtype} needs {expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dt).reshape(shape).astype(np.dtype(dtype))  # a writable copy


def encode_image(image, fmt: str | None = None, quality: int = 95) -> bytes | dict[str, Any]:
    """An image for the wire: a raw typed array (``fmt=None``), or ``fmt="jpeg"`` / ``"png"`` bytes.
    Paths are read and sent as their file bytes."""
    if isinstance(image, (str, os.PathLike)):
        with open(image, "rb") as f:
            return f.read()
    if isinstance(image, (bytes, bytearray)):
        return bytes(image)
    arr = np.asarray(image)
    if fmt is None:
        return encode_array(arr)
    import cv2

    if arr.ndim == 3:
        arr = cv2.cvtColor(arr[..., :3], cv2.COLOR_RGB2BGR)
    ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, int(quality)]) if fmt.lower() in ("jpg", "jpeg") else (".png", [])
    ok, buf = cv2.imencode(ext, arr, params)
    if not ok:
        raise ValueError(f"cannot encode an image of shape {arr.shape} as {fmt}")
    return buf.tobytes()


def decode_image(obj: Any, what: str = "image") -> np.ndarray:
    """RGB uint8 (H, W, 3) from PNG/JPEG bytes or a typed uint8 array (grey and RGBA accepted)."""
    if isinstance(obj, bytes):
        import cv2

        buf = np.frombuffer(obj, np.uint8)
        if len(buf) < 8:
            raise WireError(f"{what}: {len(buf)} bytes is not an image")
        arr = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise WireError(f"{what}: cannot decode the image bytes (PNG or JPEG expected)")
        if arr.dtype != np.uint8:
            raise WireError(f"{what}: 8-bit images only, got {arr.dtype}")
        if arr.ndim == 2:
            arr = cv2.cvtColor(arr, cv2.COLOR_GRAY2RGB)
        elif arr.shape[2] == 4:
            arr = cv2.cvtColor(arr, cv2.COLOR_BGRA2RGB)
        else:
            arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    elif is_array(obj):
        arr = decode_array(obj, what)
    else:
        raise WireError(f"{what} must be PNG/JPEG bytes or a typed uint8 array")
    if arr.dtype != np.uint8:
        raise WireError(f"{what}: uint8 pixels expected, got {arr.dtype}")
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    if arr.ndim != 3 or arr.shape[-1] not in (3, 4) or 0 in arr.shape:
        raise WireError(f"{what}: (H, W, 3) pixels expected, got shape {tuple(arr.shape)}")
    if arr.shape[0] * arr.shape[1] > MAX_IMAGE_PIXELS:
        raise WireError(f"{what}: {arr.shape[1]}x{arr.shape[0]} is larger than the limit of {MAX_IMAGE_PIXELS} pixels")
    return np.ascontiguousarray(arr[..., :3])


def decode_video(obj: Any, fmt: str | None = None, topic: str | None = None) -> np.ndarray:
    """(N, H, W, 3) uint8 context frames from video-file bytes (``fmt``: the file suffix, "mp4" by
    default; "mcap" / "db3" for a rosbag2 file), a list of images, or a typed (N, H, W, 3) array."""
    if isinstance(obj, bytes):
        suffix = "." + (fmt or "mp4").lstrip(".").lower()
        if not suffix[1:].isalnum() or len(suffix) > 8:
            raise WireError(f"context_format must be a file suffix such as mp4, got {fmt!r}")
        with tempfile.TemporaryDirectory(prefix="nolo-upload-") as tmp:
            path = os.path.join(tmp, "context" + suffix)
            with open(path, "wb") as f:
                f.write(obj)
            try:
                from nolo.data.recordings import read_frames

                frames = read_frames(path, topic=topic)
            except ValueError as exc:
                raise WireError(f"context: {exc}".replace(path, "<upload>")) from None
    elif isinstance(obj, list):
        if len(obj) > MAX_CONTEXT_FRAMES:
            raise WireError(f"context: {len(obj)} frames is more than the limit of {MAX_CONTEXT_FRAMES}")
        frames = [decode_image(x, f"context frame {i}") for i, x in enumerate(obj)]
        if len({f.shape for f in frames}) > 1:
            raise WireError("context frames must all have the same size")
        frames = np.stack(frames) if frames else np.zeros((0, 1, 1, 3), np.uint8)
    elif is_array(obj):
        frames = decode_array(obj, "context")
    else:
        raise WireError("context must be video-file bytes, a list of images or a typed (N, H, W, 3) uint8 array")
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise WireError(f"context must be (N, H, W, 3) uint8 frames, got shape {tuple(frames.shape)} {frames.dtype}")
    if len(frames) < 2:
        raise WireError(f"a context video needs at least 2 frames, got {len(frames)}")
    return frames
