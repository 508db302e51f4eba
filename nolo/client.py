"""PolicyClient: a `nolo serve` policy with the same reset / act as the in-process NoloPolicy.

    policy = NoloPolicy("model.nolo")                       # in-process
    policy = PolicyClient("ws://gpu-box:8765", token=...)   # the same calls, served remotely
    policy.reset("walk.mp4", "goal.png")
    action = policy.act(frame)                             # primitive action code
    policy.last_reply["confidence"], policy.last_reply["timing"]

A lost connection is retried with exponential backoff; a retried act carries the same sequence
number, so the server answers it from its record instead of stepping the policy twice. When the
server stays unreachable the call raises `ServerUnavailable` with one line naming the URL.
Error replies raise `RemotePolicyError` (a ValueError, like NoloPolicy's input errors).
"""

from __future__ import annotations

import os
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from nolo.serving.wire import encode_array, encode_image, packb, unpackb

RAW_CONTEXT_LIMIT = 32 * 2**20


class ServerUnavailable(ConnectionError):
    """The policy server cannot be reached (after the retries)."""


class RemotePolicyError(ValueError):
    """The server answered with an error reply."""

    def __init__(self, code: str, message: str):
        super().__init__(f"policy server: {message} ({code})")
        self.code = code


class PolicyClient:
    """A remote policy; see the module docstring. ``image_format``: how frames travel, "raw"
    (exact pixels, the default), "jpeg" or "png"."""

    name = "remote"

    def __init__(self, url: str = "ws://127.0.0.1:8765", token: str | None = None, *, retries: int = 5,
                 backoff: float = 0.1, timeout: float = 60.0, image_format: str = "raw", jpeg_quality: int = 90,
                 session: str | None = None, max_message_bytes: int = 128 * 2**20):
        if image_format not in ("raw", "jpeg", "png"):
            raise ValueError(f"image_format must be raw, jpeg or png, got {image_format!r}")
        self.url = url
        self.token = token if token is not None else os.environ.get("NOLO_TOKEN") or None
        self.retries, self.backoff, self.timeout = int(retries), float(backoff), float(timeout)
        self.image_format, self.jpeg_quality = image_format, int(jpeg_quality)
        self.max_message_bytes = int(max_message_bytes)
        self.session = session
        self.last_reply: dict[str, Any] | None = None
        self._seq = 0
        self._ws = None

    # ------------------------------------------------------------------ connection
    def _connect(self):
        from websockets.sync.client import connect

        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        # entered as a context manager (closed by _drop): websockets >= 17.1 warns otherwise
        self._ws = connect(self.url, additional_headers=headers, open_timeout=self.timeout, close_timeout=2,
                           max_size=self.max_message_bytes, compression=None, proxy=None).__enter__()
        return self._ws

    def _request(self, msg: dict) -> dict:
        from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

        data = packb(msg)
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            if attempt:
                time.sleep(min(self.backoff * 2 ** (attempt - 1), 5.0))
            try:
                ws = self._ws or self._connect()
                ws.send(data)
                reply = unpackb(ws.recv(timeout=self.timeout))
                break
            except InvalidStatus as exc:
                status = exc.response.status_code
                if status in (401, 403):
                    raise ServerUnavailable(f"policy server {self.url} refused the connection: bad or missing token (HTTP {status})") from None
                last = exc
            except ConnectionClosed as exc:
                self._ws = None
                if exc.rcvd is not None and exc.rcvd.code == 1009:
                    raise RemotePolicyError("too_large", f"message of {len(data)} bytes is over the server's limit") from None
                last = exc
            except (OSError, TimeoutError, InvalidHandshake) as exc:
                self._drop()
                last = exc
        else:
            raise ServerUnavailable(f"policy server {self.url} unreachable after {self.retries + 1} tries: "
                                    f"{type(last).__name__}: {last}") from None
        if not isinstance(reply, dict):
            raise RemotePolicyError("bad_reply", "reply is not a map")
        self.last_reply = reply
        if reply.get("type") == "error":
            raise RemotePolicyError(str(reply.get("code")), str(reply.get("error")))
        return reply

    def _drop(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:  # noqa: BLE001 - already gone
                pass
        self._ws = None

    # ------------------------------------------------------------------ policy protocol
    def _image(self, image):
        if isinstance(image, (str, os.PathLike, bytes, bytearray)):
            return encode_image(image)  # a file's or a camera's JPEG / PNG bytes, sent as they are
        arr = np.asarray(image)
        if self.image_format == "raw":
            return encode_array(np.ascontiguousarray(arr, dtype=np.uint8) if arr.dtype == np.uint8 else arr)
        return encode_image(arr, self.image_format, self.jpeg_quality)

    def _context(self, context) -> tuple[Any, str | None]:
        if isinstance(context, (str, os.PathLike)):
            path = Path(context)
            if path.is_file():  # a video or a one-file rosbag2: sent as it is, decoded by the server
                return path.read_bytes(), path.suffix.lstrip(".") or None
            from nolo.data.recordings import read_frames

            context = read_frames(path)  # a recording folder: decoded here
        frames = np.asarray(context)
        if self.image_format == "raw" and frames.nbytes <= RAW_CONTEXT_LIMIT:
            return encode_array(frames), None
        fmt = "jpeg" if self.image_format == "raw" else self.image_format
        return [encode_image(f, fmt, self.jpeg_quality) for f in frames], None

    def reset(self, context, goal_image, context_actions=None, seed: int | None = None) -> None:
        """Start an episode on the server (a new session, or this client's session again)."""
        self.session = self.session or uuid.uuid4().hex
        payload, fmt = self._context(context)
        msg: dict[str, Any] = {"type": "reset", "session": self.session, "context": payload, "goal": self._image(goal_image)}
        if fmt:
            msg["context_format"] = fmt
        if context_actions is not None:
            msg["context_actions"] = encode_array(np.asarray(context_actions, dtype=np.int64))
        if seed is not None:
            msg["seed"] = int(seed)
        self._request(msg)

    def act(self, observation) -> int:
        """The next primitive action for an RGB observation."""
        if self.session is None:
            raise ValueError("call reset(context, goal_image) before act()")
        self._seq += 1
        reply = self._request({"type": "act", "session": self.session, "seq": self._seq, "frame": self._image(observation)})
        return int(reply["action"])

    def close(self) -> None:
        """End the session on the server and the connection."""
        if self.session is not None and self._ws is not None:
            try:
                self._request({"type": "close", "session": self.session})
            except (ServerUnavailable, RemotePolicyError):
                pass
        self.session = None
        self._drop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def healthz(url: str, timeout: float = 5.0) -> dict:
    """The server's GET /healthz as a dict (http:// or ws:// URL)."""
    import json
    import urllib.request

    http = url.replace("ws://", "http://", 1).replace("wss://", "https://", 1).rstrip("/") + "/healthz"
    with urllib.request.urlopen(http, timeout=timeout) as r:  # noqa: S310 - the user's own server
        return json.loads(r.read())


__all__ = ["PolicyClient", "RemotePolicyError", "ServerUnavailable", "healthz"]
