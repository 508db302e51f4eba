"""`nolo serve`: any navigator behind a websocket speaking msgpack (schemas in docs/serving.md).

    server = PolicyServer(lambda: NoloPolicy("model.nolo"))
    asyncio.run(server.serve("127.0.0.1", 8765))          # or: nolo serve model.nolo

One policy state per session and many sessions at once: the policy is loaded once and each
session gets its own copy of its state with the network weights shared (a deep copy that keeps
every torch module by reference), so a new session costs no disk read. Decoding and the policy
run in a thread pool so the event loop keeps answering other sessions, pings and /healthz.
Sessions outlive their connection (a client that reconnects carries on with its session id)
and are dropped after ``session_ttl`` idle seconds or on ``close``.

Security: loopback by default; any other host needs a bearer token (``Authorization: Bearer
<token>``), checked before the websocket handshake; messages are msgpack with typed arrays,
never pickle; a size limit on every message.
"""

from __future__ import annotations

import asyncio
import copy
import hmac
import inspect
import ipaddress
import json
import logging
import time
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from http import HTTPStatus
from typing import Any

import numpy as np

from nolo.actions import ACTION_NAMES, Action
from nolo.serving.wire import WireError, decode_array, decode_image, decode_video, packb, unpackb

log = logging.getLogger("nolo.serve")

PROTOCOL_VERSION = 1
DEFAULT_PORT = 8765
DEFAULT_MAX_MESSAGE = 64 * 2**20


def is_loopback(host: str) -> bool:
    if host in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_listen(host: str, token: str | None) -> None:
    """Refuse to listen beyond loopback without a token (one-line ValueError)."""
    if not is_loopback(host) and not token:
        raise ValueError(f"refusing to listen on {host} without a token: pass --token or set NOLO_TOKEN "
                         "(only loopback hosts may run without one)")


def _shared_modules(obj: Any, depth: int = 0, out: dict[int, Any] | None = None) -> dict[int, Any]:
    """id -> object for every torch module reachable through plain attributes (to share on copy)."""
    out = {} if out is None else out
    if depth > 4 or not hasattr(obj, "__dict__"):
        return out
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        return out
    for value in vars(obj).values():
        if isinstance(value, torch.nn.Module):
            out[id(value)] = value
        elif hasattr(value, "__dict__") and not isinstance(value, type) and id(value) not in out:
            _shared_modules(value, depth + 1, out)
    return out


def fork_policy(template: Any, factory: Callable[[], Any]) -> Any:
    """A fresh policy with its own state and the template's weights; a new one from `factory`
    when the template cannot be copied."""
    try:
        return copy.deepcopy(template, _shared_modules(template))
    except Exception:  # noqa: BLE001 - any policy that cannot be deep-copied is built anew
        return factory()


def _accepts(fn, name: str) -> bool:
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


class _Probe:
    """Keeps the output of a NoloPolicy-like policy's last recurrent step (per session), for the
    confidence of its decision."""

    def __init__(self, policy):
        self.out = None
        step = getattr(policy, "_step", None)
        if callable(step):
            def wrapped(obs, _step=step):
                self.out = _step(obs)
                return self.out

            policy._step = wrapped


def _confidence(policy, probe: _Probe, action: int) -> float | None:
    own = getattr(policy, "last_confidence", None)
    if own is not None:
        return float(own)
    if probe.out is None or getattr(probe.out, "logits", None) is None:
        return None
    if action == Action.STOP:
        return float(getattr(policy, "last_stop_probability", float("nan")))
    k = getattr(policy, "last_semantic", None)
    if k is None:
        return None
    return float(probe.out.logits.float().softmax(-1)[0, int(k)])


@dataclass
class Session:
    id: str
    policy: Any
    probe: _Probe
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    last_used: float = field(default_factory=time.monotonic)
    ready: bool = False
    steps: int = 0
    last_seq: int | None = None
    last_reply: dict | None = None


class PolicyServer:
    """Serve a policy factory over a websocket; see the module docstring."""

    def __init__(self, factory: Callable[[], Any], *, token: str | None = None, max_message_bytes: int = DEFAULT_MAX_MESSAGE,
                 max_sessions: int = 64, session_ttl: float = 600.0, workers: int = 2, name: str = "policy"):
        self.factory = factory
        self.template = factory()
        self.token = token or None
        self.max_message_bytes = int(max_message_bytes)
        self.max_sessions, self.session_ttl = int(max_sessions), float(session_ttl)
        self.name = name
        self.sessions: dict[str, Session] = {}
        self.executor = ThreadPoolExecutor(max_workers=max(1, int(workers)), thread_name_prefix="nolo-policy")
        self.started = time.time()
        self.requests = 0
        self.errors = 0
        self._server = None

    # ------------------------------------------------------------------ HTTP side
    def _authorised(self, headers) -> bool:
        if not self.token:
            return True
        got = headers.get("Authorization", "")
        return hmac.compare_digest(got.encode(), f"Bearer {self.token}".encode())

    def process_request(self, connection, request):
        path = request.path.split("?", 1)[0]
        if path == "/healthz":
            body = json.dumps({"status": "ok", "policy": self.name, "protocol": PROTOCOL_VERSION,
                               "sessions": len(self.sessions), "max_message_bytes": self.max_message_bytes,
                               "uptime_s": round(time.time() - self.started, 1)})
            response = connection.respond(HTTPStatus.OK, body + "\n")
            response.headers["Content-Type"] = "application/json"
            return response
        if not self._authorised(request.headers):
            return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong bearer token\n")
        if request.headers.get("Upgrade", "").lower() != "websocket":
            return connection.respond(HTTPStatus.NOT_FOUND, "websocket on /, GET /healthz for health\n")
        return None

    # ------------------------------------------------------------------ websocket side
    async def handler(self, connection) -> None:
        current: dict[str, str | None] = {"session": None}
        try:
            async for raw in connection:
                reply = await self.dispatch(raw, current)
                await connection.send(packb(reply))
        except Exception as exc:  # noqa: BLE001 - a dropped connection ends only itself
            log.debug("connection ended: %s", exc)

    async def dispatch(self, raw, current: dict[str, str | None]) -> dict:
        """One message in, one reply out; never raises."""
        self.requests += 1
        request_id = None
        try:
            if isinstance(raw, (bytes, bytearray)) and len(raw) > self.max_message_bytes:
                raise WireError(f"message of {len(raw)} bytes is larger than the limit of {self.max_message_bytes}")
            msg = unpackb(raw)
            if not isinstance(msg, dict):
                raise WireError("a message must be a map with a 'type'")
            request_id = msg.get("id")
            kind = msg.get("type")
            if kind == "reset":
                reply = await self._reset(msg, current)
            elif kind == "act":
                reply = await self._act(msg, current)
            elif kind == "close":
                reply = self._close(msg, current)
            elif kind == "ping":
                reply = {"type": "pong", "protocol": PROTOCOL_VERSION, "policy": self.name}
            else:
                raise WireError(f"unknown message type {kind!r}: expected reset, act, close or ping")
        except WireError as exc:
            reply = self._error("bad_message", str(exc))
        except KeyError as exc:
            reply = self._error("unknown_session", f"no session {exc.args[0]!r} (closed, expired or the server restarted): reset again")
        except ValueError as exc:
            reply = self._error("bad_input", str(exc))
        except Exception as exc:  # noqa: BLE001 - a policy failure answers this message only
            log.exception("policy error")
            reply = self._error("policy_error", f"{type(exc).__name__}: {exc}")
        if request_id is not None:
            reply["id"] = request_id
        return reply

    def _error(self, code: str, message: str) -> dict:
        self.errors += 1
        return {"type": "error", "code": code, "error": message.splitlines()[0] if message else code}

    async def _run(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self.executor, fn, *args)

    def _session_id(self, msg: dict, current: dict) -> str:
        sid = msg.get("session", current["session"])
        if sid is None:
            raise WireError("no session: send reset first (or give 'session')")
        if not isinstance(sid, str):
            raise WireError("session must be a string")
        return sid

    def _expire(self) -> None:
        now = time.monotonic()
        for sid, s in list(self.sessions.items()):
            if now - s.last_used > self.session_ttl and not s.lock.locked():
                del self.sessions[sid]

    async def _reset(self, msg: dict, current: dict) -> dict:
        sid = msg.get("session")
        if sid is not None and (not isinstance(sid, str) or not 0 < len(sid) <= 128):
            raise WireError("session must be a string of 1-128 characters")
        if "context" not in msg or "goal" not in msg:
            raise WireError("reset needs 'context' and 'goal'")
        seed = msg.get("seed")
        if seed is not None and not isinstance(seed, int):
            raise WireError("seed must be an int")
        fmt, topic = msg.get("context_format"), msg.get("topic")
        if fmt is not None and not isinstance(fmt, str) or topic is not None and not isinstance(topic, str):
            raise WireError("context_format and topic must be strings")

        def decode():
            frames = decode_video(msg["context"], fmt, topic)
            goal = decode_image(msg["goal"], "goal")
            actions = msg.get("context_actions")
            if actions is not None:
                actions = decode_array(actions, "context_actions") if isinstance(actions, dict) else np.asarray(actions)
                if actions.ndim != 1 or not np.issubdtype(actions.dtype, np.integer):
                    raise WireError("context_actions must be a 1-d list or array of ints")
            return frames, goal, actions

        t0 = time.perf_counter()
        frames, goal, actions = await self._run(decode)
        t1 = time.perf_counter()
        self._expire()
        session = self.sessions.get(sid) if sid else None
        if session is None:
            if len(self.sessions) >= self.max_sessions:
                raise WireError(f"too many sessions ({self.max_sessions}): close one first")
            sid = sid or uuid.uuid4().hex
            policy = await self._run(fork_policy, self.template, self.factory)
            session = Session(sid, policy, _Probe(policy))
            self.sessions[sid] = session
        async with session.lock:
            kwargs = {}
            if actions is not None:
                kwargs["context_actions"] = actions
            if seed is not None:
                kwargs["seed"] = seed
            reset = session.policy.reset
            kwargs = {k: v for k, v in kwargs.items() if _accepts(reset, k)}
            t2 = time.perf_counter()
            await self._run(lambda: reset(frames, goal, **kwargs))
            t3 = time.perf_counter()
            session.ready, session.steps, session.last_seq, session.last_reply = True, 0, None, None
            session.last_used = time.monotonic()
        current["session"] = sid
        return {"type": "reset", "session": sid, "context_frames": int(len(frames)),
                "timing": {"decode_ms": round((t1 - t0) * 1e3, 3), "policy_ms": round((t3 - t2) * 1e3, 3)}}

    async def _act(self, msg: dict, current: dict) -> dict:
        sid = self._session_id(msg, current)
        session = self.sessions[sid]
        if "frame" not in msg:
            raise WireError("act needs 'frame'")
        seq = msg.get("seq")
        if seq is not None and not isinstance(seq, int):
            raise WireError("seq must be an int")
        async with session.lock:
            session.last_used = time.monotonic()
            if seq is not None and seq == session.last_seq and session.last_reply is not None:
                return dict(session.last_reply, replayed=True)  # a retried act: same answer, no second step
            t0 = time.perf_counter()
            frame = await self._run(decode_image, msg["frame"], "frame")
            t1 = time.perf_counter()

            def step():
                session.probe.out = None
                action = int(session.policy.act(frame))
                return action, _confidence(session.policy, session.probe, action)

            action, confidence = await self._run(step)
            t2 = time.perf_counter()
            session.steps += 1
            stop_p = getattr(session.policy, "last_stop_probability", None)
            reply = {"type": "action", "session": sid, "step": session.steps, "action": action,
                     "action_name": ACTION_NAMES.get(action, str(action)), "stop": action == Action.STOP,
                     "confidence": confidence,
                     "stop_probability": None if stop_p is None or stop_p != stop_p else float(stop_p),
                     "timing": {"decode_ms": round((t1 - t0) * 1e3, 3), "policy_ms": round((t2 - t1) * 1e3, 3)}}
            if seq is not None:
                reply["seq"] = seq
                session.last_seq, session.last_reply = seq, reply
        current["session"] = sid
        return reply

    def _close(self, msg: dict, current: dict) -> dict:
        sid = self._session_id(msg, current)
        existed = self.sessions.pop(sid, None) is not None
        if current["session"] == sid:
            current["session"] = None
        return {"type": "closed", "session": sid, "existed": existed}

    # ------------------------------------------------------------------ running
    async def start(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT):
        from websockets.asyncio.server import serve

        check_listen(host, self.token)
        # frames up to twice the limit are read and answered with an error reply; larger ones
        # close the connection (websocket code 1009) without being read
        self._server = await serve(self.handler, host, port, process_request=self.process_request,
                                   max_size=2 * self.max_message_bytes, compression=None, ping_interval=20,
                                   ping_timeout=60)
        return self._server

    @property
    def port(self) -> int:
        return self._server.sockets[0].getsockname()[1]

    async def serve(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, ready: Callable[[int], None] | None = None):
        await self.start(host, port)
        if ready is not None:
            ready(self.port)
        try:
            await self._server.serve_forever()
        finally:
            self.executor.shutdown(wait=False, cancel_futures=True)


class ServerThread:
    """A PolicyServer on its own event loop in a daemon thread (tests, notebooks, the ROS 2 node).

        with ServerThread(PolicyServer(factory)) as url:   # ws://127.0.0.1:<free port>
            PolicyClient(url).reset(...)
    """

    def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0):
        import threading

        self.server, self.host, self.port = server, host, port
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True, name="nolo-serve")

    def start(self) -> str:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self.server.start(self.host, self.port), self.loop).result(timeout=60)
        self.port = self.server.port
        return f"ws://{self.host}:{self.port}"

    def stop(self) -> None:
        async def shutdown():
            self.server._server.close()
            await self.server._server.wait_closed()

        if self.server._server is not None:
            asyncio.run_coroutine_threadsafe(shutdown(), self.loop).result(timeout=30)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=30)
        self.server.executor.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> str:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def policy_factory(target: str, **kwargs) -> tuple[Callable[[], Any], str]:
    """A factory for `nolo serve TARGET`: a run folder or bundle (NoloPolicy), or a method spec
    "KIND[:key=value,...]" as `nolo eval -m` takes (random, topological, import:factory=...)."""
    from pathlib import Path

    if Path(target).is_file():
        # a bundle: its encoders are checked once and its label backend is the default
        from nolo.serving.policy import NoloPolicy
        from nolo.training.bundle import check_encoders, read_metadata

        check_encoders(target)
        kwargs = {"label_backend": read_metadata(target).get("label_backend", "dis"), **kwargs}
        return (lambda: NoloPolicy(target, **kwargs)), f"nolo:{target}"
    if Path(target).exists():
        from nolo.serving.policy import NoloPolicy

        return (lambda: NoloPolicy(target, **kwargs)), f"nolo:{target}"
    from nolo.evaluation.api import parse_methods
    from nolo.evaluation.policies import POLICY_KINDS, make_policy

    kind = target.partition(":")[0]
    if kind not in POLICY_KINDS:
        raise ValueError(f"{target!r} is neither a run folder / bundle nor a method spec ({', '.join(POLICY_KINDS)})")
    spec = parse_methods([f"served={target}"])["served"][0]
    spec.update(kwargs)
    return (lambda: make_policy(spec)), target


def serve(target: str, host: str = "127.0.0.1", port: int = DEFAULT_PORT, token: str | None = None,
          max_message_bytes: int = DEFAULT_MAX_MESSAGE, workers: int = 2, max_sessions: int = 64,
          session_ttl: float = 600.0, ready: Callable[[int], None] | None = None, **policy_kwargs) -> None:
    """What `nolo serve` does: check the host/token pair, load the policy, serve until interrupted."""
    check_listen(host, token)
    factory, name = policy_factory(target, **policy_kwargs)
    server = PolicyServer(factory, token=token, max_message_bytes=max_message_bytes, workers=workers,
                          max_sessions=max_sessions, session_ttl=session_ttl, name=name)
    asyncio.run(server.serve(host, port, ready))


__all__ = ["DEFAULT_PORT", "PolicyServer", "ServerThread", "check_listen", "fork_policy", "is_loopback", "policy_factory", "serve"]
