"""The LMM baseline client against a local OpenAI-compatible server: the request (prompt word
for word, K = 16 images, key), action extraction, retries on garbage, the random fallback."""

import base64
import io
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from nolo.actions import Action
from nolo.evaluation.lmm import PROMPT, LMMPolicy, parse_action

PAPER_PROMPT = (
    "These frames pertain to a navigation task. The goal of the video is represented by the last frame, and the "
    "second-to-last frame is the current observation. Choose the best action from [move forward, turn left, turn right, "
    "stop] that will help achieve the goal depicted in the last frame of the video. Please provide the selected action "
    "directly."
)


class Server:
    """Replies with the queued (status, body) pairs in order; records every request."""

    def __init__(self):
        self.replies, self.requests = [], []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                outer.requests.append({"path": self.path, "headers": dict(self.headers), "body": json.loads(body)})
                status, payload = outer.replies.pop(0) if outer.replies else (200, chat("move forward"))
                data = payload.encode() if isinstance(payload, str) else payload
                self.send_response(status)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()


def chat(text):
    return json.dumps({"choices": [{"message": {"role": "assistant", "content": text}}]})


@pytest.fixture
def server():
    s = Server()
    yield s
    s.httpd.shutdown()
    s.httpd.server_close()


def frames(n=40, size=32):
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def test_prompt_is_the_papers_word_for_word():
    assert PROMPT == PAPER_PROMPT


@pytest.mark.parametrize("text,action", [
    ("move forward", Action.MOVE_FORWARD), ("I would **Turn Left**.", Action.TURN_LEFT),
    ("Action: turn_right", Action.TURN_RIGHT), ("STOP", Action.STOP), ("forward.", Action.MOVE_FORWARD),
    ("The goal is ahead; move forward, then turn left.", Action.MOVE_FORWARD),
    ("I cannot tell.", None), ("", None), (None, None), ("leftover stopgap", None),
])
def test_parse_action(text, action):
    assert parse_action(text) == (None if action is None else int(action))


def test_request_carries_prompt_queue_and_key(server):
    ctx = frames()
    goal = np.full((48, 48, 3), 200, np.uint8)
    obs = np.full((64, 64, 3), 10, np.uint8)
    pol = LMMPolicy(endpoint=server.url, model="tiny-lmm", api_key="k123", image_size=32)
    pol.reset(ctx, goal)
    server.replies = [(200, chat("Turn right."))]
    assert pol.act(obs) == Action.TURN_RIGHT
    req = server.requests[0]
    assert req["path"] == "/v1/chat/completions" and req["headers"]["Authorization"] == "Bearer k123"
    body = req["body"]
    assert body["model"] == "tiny-lmm"
    content = body["messages"][0]["content"]
    assert content[0] == {"type": "text", "text": PAPER_PROMPT}
    images = [c["image_url"]["url"] for c in content[1:]]
    assert len(images) == 16 and all(u.startswith("data:image/png;base64,") for u in images)
    import imageio.v3 as iio

    decoded = [iio.imread(io.BytesIO(base64.b64decode(u.split(",", 1)[1]))) for u in images]
    assert (decoded[-1] == 200).all() and (decoded[-2] == 10).all()  # goal last, observation second to last
    assert decoded[0].shape == (32, 32, 3) and np.array_equal(decoded[0], ctx[0])  # first context frame first
    assert np.array_equal(decoded[13], ctx[-1])  # 14 context frames spanning the video


def test_garbage_replies_are_retried_then_a_random_action(server):
    pol = LMMPolicy(endpoint=server.url + "/chat/completions", model="m", api_key="", seed=5)
    pol.reset(frames(), frames(1)[0])
    server.replies = [(200, "not json at all"), (500, "oops"), (200, chat("I am not sure")), (200, chat("turn left"))]
    assert pol.act(frames(1)[0]) == Action.TURN_LEFT  # the third retry succeeds
    assert len(server.requests) == 4 and "Authorization" not in server.requests[0]["headers"]
    assert pol.stats == {"requests": 4, "failed_requests": 2, "invalid_replies": 1, "random_fallbacks": 0}
    server.replies = [(200, json.dumps({"choices": []})), (200, chat("??")), (404, "no"), (200, b"\xff\xfe")]
    a = pol.act(frames(1)[0])
    assert a in (0, 1, 2) and pol.stats["random_fallbacks"] == 1 and len(server.requests) == 8
    # the fallback draw is seeded per episode
    again = LMMPolicy(endpoint="http://127.0.0.1:9/v1", model="m", seed=5, timeout=2, retries=0)
    draws = []
    for _ in range(2):
        again.reset(frames(), frames(1)[0], seed=11)
        draws.append([again.act(frames(1)[0]) for _ in range(5)])
    assert draws[0] == draws[1] and again.stats["failed_requests"] == 10


def test_configuration_from_environment_and_errors(monkeypatch, server):
    monkeypatch.setenv("NOLO_LMM_ENDPOINT", server.url)
    monkeypatch.setenv("NOLO_LMM_MODEL", "env-model")
    monkeypatch.setenv("NOLO_LMM_API_KEY", "envkey")
    pol = LMMPolicy()
    pol.reset(frames(), frames(1)[0])
    assert pol.act(frames(1)[0]) == Action.MOVE_FORWARD
    assert server.requests[0]["body"]["model"] == "env-model"
    assert server.requests[0]["headers"]["Authorization"] == "Bearer envkey"
    with pytest.raises(ValueError, match="reset"):
        LMMPolicy().act(frames(1)[0])
    monkeypatch.delenv("NOLO_LMM_MODEL")
    with pytest.raises(ValueError, match="model name missing"):
        LMMPolicy()
    monkeypatch.delenv("NOLO_LMM_ENDPOINT")
    with pytest.raises(ValueError, match="endpoint missing"):
        LMMPolicy(model="m")
    with pytest.raises(ValueError, match="http"):
        LMMPolicy(endpoint="ftp://x", model="m")
