"""The paper's LMM baseline (appendix "LMM Baselines") over an OpenAI-compatible chat endpoint.

A queue of K = 16 images goes with every request: K - 2 context frames sampled uniformly
from the video, the current observation (second to last) and the goal image (last), with
the paper's prompt word for word. The action is read from the reply with a regular
expression; an invalid reply or a failed request is retried up to three times, then a random
action (MoveForward / TurnLeft / TurnRight) is taken.

Endpoint, model and key come from the arguments or the environment: NOLO_LMM_ENDPOINT (a
base URL such as http://host:8000/v1, or the full .../chat/completions URL), NOLO_LMM_MODEL,
NOLO_LMM_API_KEY (optional). Only the standard library talks to the server.
"""

from __future__ import annotations

import base64
import io
import json
import os
import re
import urllib.error
import urllib.request

import numpy as np

from nolo.actions import Action

PROMPT = (
    "These frames pertain to a navigation task. The goal of the video is represented by the last frame, "
    "and the second-to-last frame is the current observation. Choose the best action from "
    "[move forward, turn left, turn right, stop] that will help achieve the goal depicted in the last frame "
    "of the video. Please provide the selected action directly."
)

_ACTION_RE = re.compile(r"\b(move[\s_-]*forward|forward|turn[\s_-]*left|turn[\s_-]*right|stop)\b", re.IGNORECASE)


def parse_action(text) -> int | None:
    """The first action named in a reply, or None when it names none."""
    if not isinstance(text, str):
        return None
    m = _ACTION_RE.search(text)
    if m is None:
        return None
    word = re.sub(r"[\s_-]+", " ", m.group(1).lower())
    if "forward" in word:
        return int(Action.MOVE_FORWARD)
    if "left" in word:
        return int(Action.TURN_LEFT)
    if "right" in word:
        return int(Action.TURN_RIGHT)
    return int(Action.STOP)


def _png_data_url(image: np.ndarray, size: int | None) -> str:
    import imageio.v3 as iio

    img = np.asarray(image)
    if size and img.shape[0] != size:
        import cv2

        img = cv2.resize(np.ascontiguousarray(img), (size, size), interpolation=cv2.INTER_AREA)
    buf = io.BytesIO()
    iio.imwrite(buf, img, extension=".png")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def chat_url(endpoint: str) -> str:
    endpoint = endpoint.rstrip("/")
    return endpoint if endpoint.endswith("/chat/completions") else endpoint + "/chat/completions"


class LMMPolicy:
    name = "lmm"
    needs_labels = False

    def __init__(self, endpoint: str | None = None, model: str | None = None, api_key: str | None = None,
                 queue_size: int = 16, retries: int = 3, timeout: float = 60.0, image_size: int | None = 224,
                 temperature: float = 0.0, max_tokens: int = 32, seed: int = 0):
        self.endpoint = endpoint or os.environ.get("NOLO_LMM_ENDPOINT")
        self.model = model or os.environ.get("NOLO_LMM_MODEL")
        self.api_key = api_key if api_key is not None else os.environ.get("NOLO_LMM_API_KEY")
        if not self.endpoint:
            raise ValueError("LMM endpoint missing: pass endpoint= or set NOLO_LMM_ENDPOINT")
        if not self.endpoint.startswith(("http://", "https://")):
            raise ValueError(f"LMM endpoint must be an http(s) URL, got {self.endpoint!r}")
        if not self.model:
            raise ValueError("LMM model name missing: pass model= or set NOLO_LMM_MODEL")
        if queue_size < 3:
            raise ValueError(f"queue_size must be >= 3 (context, observation, goal), got {queue_size}")
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.url = chat_url(self.endpoint)
        self.queue_size, self.retries, self.timeout = int(queue_size), int(retries), float(timeout)
        self.image_size, self.temperature, self.max_tokens = image_size, float(temperature), int(max_tokens)
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.context_urls: list[str] | None = None
        self.stats = {"requests": 0, "failed_requests": 0, "invalid_replies": 0, "random_fallbacks": 0}

    def reset(self, context_frames, goal_image, context_actions=None, seed: int | None = None) -> None:
        from nolo.serving.policy import load_image, load_video

        frames = load_video(context_frames)
        idx = np.linspace(0, len(frames) - 1, self.queue_size - 2).round().astype(int)
        self.context_urls = [_png_data_url(frames[i], self.image_size) for i in idx]
        self.goal_url = _png_data_url(load_image(goal_image), self.image_size)
        self.rng = np.random.default_rng(self.seed if seed is None else [self.seed, int(seed)])

    def _request(self, obs_url: str) -> str:
        content = [{"type": "text", "text": PROMPT}]
        content += [{"type": "image_url", "image_url": {"url": u}} for u in (*self.context_urls, obs_url, self.goal_url)]
        body = {"model": self.model, "messages": [{"role": "user", "content": content}],
                "temperature": self.temperature, "max_tokens": self.max_tokens}
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        req = urllib.request.Request(self.url, data=json.dumps(body).encode(), headers=headers, method="POST")
        with urllib.request.urlopen(req, timeout=self.timeout) as resp:
            reply = json.loads(resp.read().decode("utf-8", "replace"))
        return reply["choices"][0]["message"]["content"]

    def act(self, observation) -> int:
        if self.context_urls is None:
            raise ValueError("call reset(context_frames, goal_image) before act()")
        from nolo.serving.policy import load_image

        obs_url = _png_data_url(load_image(observation), self.image_size)
        for _ in range(1 + self.retries):
            self.stats["requests"] += 1
            try:
                text = self._request(obs_url)
            except (urllib.error.URLError, OSError, ValueError, KeyError, IndexError, TypeError):
                # a dead server, an HTTP error or a reply that is not chat JSON: try again
                self.stats["failed_requests"] += 1
                continue
            action = parse_action(text)
            if action is not None:
                return action
            self.stats["invalid_replies"] += 1
        self.stats["random_fallbacks"] += 1
        # a movement action: a random STOP would end the episode by chance
        return int(self.rng.integers(3))
