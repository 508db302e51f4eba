"""`nolo serve` and PolicyClient: a tiny trained run on a loopback port; sessions, parity with the
in-process NoloPolicy, bad and oversized messages, tokens, retries, /healthz."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

from nolo.client import PolicyClient, RemotePolicyError, ServerUnavailable, healthz
from nolo.data.dataset import Dataset
from nolo.serving.policy import NoloPolicy
from nolo.serving.server import PolicyServer, ServerThread, check_listen, policy_factory
from nolo.serving.wire import encode_array, encode_image, packb, unpackb
from tests.helpers.tiny_runs import make_tiny_run

torch.set_num_threads(1)
LIMIT = 1 << 20


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return make_tiny_run(tmp_path_factory, "train.labels=ground_truth")


@pytest.fixture(scope="module")
def scene(run):
    s = Dataset(run[0]).scenes()[0]
    return s, s.frames()


@pytest.fixture(scope="module")
def url(run):
    factory, name = policy_factory(str(run[1]))
    with ServerThread(PolicyServer(factory, name=name, max_message_bytes=LIMIT, workers=2)) as u:
        yield u


def raw_connect(url):
    from websockets.sync.client import connect

    return connect(url, max_size=None, compression=None, proxy=None).__enter__()


def test_healthz(url):
    h = healthz(url)
    assert h["status"] == "ok" and h["policy"].startswith("nolo:") and h["max_message_bytes"] == LIMIT


def test_client_acts_like_the_in_process_policy(url, run, scene):
    s, frames = scene
    local = NoloPolicy(run[1])
    local.reset(frames, frames[-1], seed=5)
    want = [local.act(f) for f in frames[:20]]
    client = PolicyClient(url)
    client.reset(frames, frames[-1], seed=5)
    got = [client.act(f) for f in frames[:20]]
    assert got == want
    r = client.last_reply
    assert r["type"] == "action" and r["action_name"] in ("MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT", "STOP")
    assert 0.0 <= r["confidence"] <= 1.0 and 0.0 <= r["stop_probability"] <= 1.0
    assert r["stop"] == (r["action"] == 3) and set(r["timing"]) == {"decode_ms", "policy_ms"}
    # the video file itself (uploaded, decoded by the server) and JPEG frames work too
    client.reset(s.video_path, frames[-1], seed=5)
    assert [client.act(f) for f in frames[:20]] == want
    jpeg = PolicyClient(url, image_format="jpeg")
    jpeg.reset(frames, frames[-1], seed=5)
    assert all(jpeg.act(f) in (0, 1, 2, 3) for f in frames[:5])
    client.close()
    jpeg.close()


def test_two_sessions_at_once(url, run, scene):
    _, frames = scene
    goals = [frames[-1], frames[10]]
    want = []
    for g in goals:
        p = NoloPolicy(run[1], epsilon=1.0)
        p.reset(frames, g, seed=1)
        want.append([p.act(f) for f in frames[:30]])
    got, errors = [None, None], []
    clients = [PolicyClient(url) for _ in goals]
    for c, g in zip(clients, goals):
        c.reset(frames, g, seed=1)

    def drive(i):
        try:
            got[i] = [clients[i].act(f) for f in frames[:30]]
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=drive, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors and clients[0].session != clients[1].session
    # epsilon=1.0 draws nothing at random: each session's actions are its own policy's
    p = NoloPolicy(run[1], epsilon=1.0)
    p.reset(frames, goals[0], seed=1)
    assert got[0] == [p.act(f) for f in frames[:30]]
    p.reset(frames, goals[1], seed=1)
    assert got[1] == [p.act(f) for f in frames[:30]]


def test_bad_messages_get_error_replies_and_the_server_lives_on(url, scene):
    _, frames = scene
    ws = raw_connect(url)
    bad = [b"\xc1\xc1garbage", packb({"type": "reset", "context": b"x"})[:-3], packb([1, 2]),
           packb({"type": "fly"}), packb({"type": "act", "frame": b"123"}),
           packb({"type": "act", "session": "nope", "frame": encode_array(frames[0])}),
           packb({"type": "reset", "context": encode_array(frames[:2]), "goal": {"dtype": "uint8", "shape": [9, 9, 3], "bytes": b"12"}}),
           packb({"type": "reset", "context": b"not a video at all", "goal": encode_image(frames[0], "png")}),
           packb({"type": "reset", "context": encode_array(frames), "goal": {"dtype": "object", "shape": [1], "bytes": b"1"}}),
           b"\x00" * (LIMIT + 10)]
    codes = []
    for msg in bad:
        ws.send(msg)
        reply = unpackb(ws.recv(timeout=30))
        assert reply["type"] == "error" and reply["error"] and "\n" not in reply["error"]
        codes.append(reply["code"])
    assert codes.count("unknown_session") == 1 and "bad_message" in codes
    ws.send("a text message")
    assert unpackb(ws.recv(timeout=30))["type"] == "error"
    # the same connection still serves a good session
    ws.send(packb({"type": "reset", "id": 7, "context": encode_array(frames), "goal": encode_array(frames[-1])}))
    reply = unpackb(ws.recv(timeout=30))
    assert reply["type"] == "reset" and reply["id"] == 7
    ws.send(packb({"type": "act", "frame": encode_image(frames[0], "jpeg")}))
    assert unpackb(ws.recv(timeout=30))["type"] == "action"
    # far over the limit: the connection is closed (1009), the server keeps serving
    from websockets.exceptions import ConnectionClosed

    ws.send(b"\x00" * (3 * LIMIT))
    with pytest.raises(ConnectionClosed):
        ws.recv(timeout=30)
    client = PolicyClient(url)
    client.reset(frames, frames[-1])
    assert client.act(frames[0]) in (0, 1, 2, 3)
    with pytest.raises(RemotePolicyError, match="over the server's limit"):
        client.act(np.zeros((1200, 1200, 3), np.uint8))  # 4.3 MB raw
    assert client.act(frames[1]) in (0, 1, 2, 3)  # the session lives on after a reconnect


def test_retried_act_is_answered_once_and_sessions_survive_reconnects(url, run, scene):
    _, frames = scene
    local = NoloPolicy(run[1])
    local.reset(frames, frames[-1], seed=2)
    want = [local.act(f) for f in frames[:8]]
    c = PolicyClient(url)
    c.reset(frames, frames[-1], seed=2)
    got = [c.act(f) for f in frames[:4]]
    again = c._request({"type": "act", "session": c.session, "seq": c._seq, "frame": encode_array(frames[3])})
    assert again["replayed"] and again["action"] == got[-1]
    c._drop()  # the connection goes; the session stays on the server
    got += [c.act(f) for f in frames[4:8]]
    assert got == want
    c.close()
    with pytest.raises(ValueError, match="reset"):
        c.act(frames[0])


def test_server_gone_is_one_clear_error():
    c = PolicyClient("ws://127.0.0.1:9", retries=2, backoff=0.01, timeout=2)
    with pytest.raises(ServerUnavailable, match=r"ws://127.0.0.1:9 unreachable after 3 tries") as err:
        c.reset(np.zeros((2, 8, 8, 3), np.uint8), np.zeros((8, 8, 3), np.uint8))
    assert "\n" not in str(err.value)


def test_token_required_off_loopback_and_checked(scene):
    _, frames = scene
    with pytest.raises(ValueError, match="without a token"):
        check_listen("0.0.0.0", None)
    check_listen("127.0.0.1", None)
    check_listen("::1", None)
    check_listen("0.0.0.0", "s3cret")
    from typer.testing import CliRunner

    from nolo.cli import app

    res = CliRunner().invoke(app, ["serve", "random", "--host", "0.0.0.0"], env={"NOLO_TOKEN": ""})
    assert res.exit_code == 2 and "without a token" in res.output
    # any navigator `nolo eval` knows is served; with a token set, clients must send it
    factory, name = policy_factory("random:seed=3")
    with ServerThread(PolicyServer(factory, name=name, token="s3cret")) as u:
        assert healthz(u)["policy"] == "random:seed=3"
        with pytest.raises(ServerUnavailable, match="token"):
            PolicyClient(u, token="wrong", retries=0).reset(frames, frames[-1])
        c = PolicyClient(u, token="s3cret")
        c.reset(frames, frames[-1])
        assert c.act(frames[0]) in (0, 1, 2) and c.last_reply["confidence"] is None


def test_remote_policy_as_an_eval_method_and_the_latency_probe(url, run, scene):
    from nolo.evaluation.api import parse_methods
    from nolo.evaluation.policies import labels_for, make_policy
    from nolo.serving.latency import measure

    _, frames = scene
    spec = parse_methods([f"remote=import:factory=nolo.client:PolicyClient,url={url}"])["remote"][0]
    policy = make_policy(spec)
    assert isinstance(policy, PolicyClient) and labels_for(spec) is None
    policy.reset(frames, frames[-1], seed=0)
    assert policy.act(frames[0]) in (0, 1, 2, 3)
    out = measure(str(run[1]), size=64, steps=6, sessions=2)
    assert out["remote_ms"]["median"] > 0 and out["concurrent"]["acts"] == 6
