"""The remote backbone: a ``ChunkPredictor`` whose model calls are requests to a policy server.

Each episode (one method object of the worker) is one ``episode_id`` on one websocket connection: its first request
starts it on the server (``reset``, its sampler seed, its method), where its method state lives from then on. The
B episodes of a control step that need a chunk send their requests on their own connections first and then read the
replies, so the server can batch them with other clients' requests. A connection is strictly request, reply, request;
one that timed out or failed is closed and never read again (a late reply cannot be taken for the next request).
No keepalive pings (on either side): between requests a client may hold the GIL for long (an env's reset), and a
missed pong must not drop its episodes; a dead peer shows as a closed socket, a silent one as the reply timeout.
Chunks are executed by ``policies.chunking.ChunkBroker`` as the server's backbone executes them in-process (its
metadata's ``chunk_execution``).

Against our own server (metadata ``capabilities`` lists ``scale``) every request carries the ``scale`` map and the
reply's trace is the in-process one. Against any other openpi server the requests are plain, the traces are None
and only greedy decoding (the server's own) is accepted.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import uuid
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from torch import nn
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI
from websockets.sync.client import ClientConnection, connect

from policies.chunking import ActionQueue, methods_for
from policies.remote.protocol import (
    CAPABILITY,
    IMAGE_KEYS,
    PROMPT_KEY,
    SCALE_KEY,
    STATE_KEY,
    executor_from_wire,
    method_to_wire,
    trace_from_wire,
)
from policies.remote.wire import WireError, packb, unpackb
from simpler_scale.core.errors import UserError
from simpler_scale.core.methods import BatchChooser, DecodingMethod
from simpler_scale.core.policy import ChunkExecutor, ChunkPrediction
from simpler_scale.core.types import Observation

CONNECT_TIMEOUT = 30.0
"""Seconds to open a connection and read the server's metadata."""
REPLY_TIMEOUT = 300.0
"""Seconds to wait for one reply (a 4B model on a busy GPU answers in well under a second per batch)."""
MAX_REPLY_BYTES = 64 * 2**20


class ServerError(UserError, RuntimeError):
    """A policy server that cannot be reached, went away, timed out, or refused a request: exit code 2, one line."""


class KeyRefused(ServerError):
    """A server that answered 401: it wants (another) API key."""


def check_url(url: str) -> None:
    if not isinstance(url, str) or not url.startswith(("ws://", "wss://")) or len(url.split("//", 1)[1]) == 0:
        raise ServerError(f"policy 'remote' takes --checkpoint ws://HOST:PORT (a running `python -m "
                          f"simpler_scale.serve`), got {url!r}")


def probe(url: str, timeout: float = 10.0) -> None:
    """Refuses a URL where no policy server answers (a server that wants an API key answers: the key is checked when
    the policy loads)."""
    check_url(url)
    with contextlib.suppress(KeyRefused):
        _Connection(url, None, timeout, timeout).close()


@dataclass
class _Episode:
    """One episode's place on the server."""

    connection: _Connection
    episode_id: str
    started: bool = False


class _Connection:
    """One websocket connection: strictly one request, then its reply."""

    def __init__(self, url: str, headers: dict[str, str] | None, connect_timeout: float, reply_timeout: float):
        self.url, self.reply_timeout, self.closed = url, reply_timeout, False
        try:
            self.socket: ClientConnection = connect(url, open_timeout=connect_timeout, additional_headers=headers,
                                                    compression=None, max_size=MAX_REPLY_BYTES, proxy=None,
                                                    ping_interval=None, legacy=True)
        except InvalidStatus as error:
            status = error.response.status_code
            if status == 401:
                raise KeyRefused(f"the policy server at {url} refused the connection: it needs an API key "
                                 f"(policy_options.api_key_env: the variable that holds it), and "
                                 f"{'this one was wrong' if headers else 'none was sent'}") from None
            raise ServerError(f"the policy server at {url} refused the connection: it answered HTTP {status}") \
                from None
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as error:
            raise ServerError(f"no policy server at {url}: {_reason(error)}; start one with `python -m "
                              f"simpler_scale.serve` or check --checkpoint") from None
        self.metadata = self._receive(connect_timeout, "metadata")
        if not isinstance(self.metadata, dict):
            self.close()
            raise ServerError(f"the server at {url} is not an openpi policy server (its first frame is no map)")

    def send(self, request: dict[str, Any]) -> None:
        try:
            self.socket.send(packb(request))
        except ConnectionClosed as error:
            self.close()
            raise ServerError(f"the connection to the policy server at {self.url} is closed ({_reason(error)})") \
                from None

    def receive(self) -> Any:
        return self._receive(self.reply_timeout, "reply")

    def _receive(self, timeout: float, what: str) -> Any:
        try:
            frame = self.socket.recv(timeout=timeout)
        except TimeoutError:
            self.close()
            raise ServerError(f"the policy server at {self.url} sent no {what} within {timeout:g} s; the connection "
                              f"was dropped") from None
        except ConnectionClosed as error:
            self.close()
            raise ServerError(f"the policy server at {self.url} went away ({_reason(error)})") from None
        if isinstance(frame, str):
            raise ServerError(f"the policy server at {self.url} refused the request: {frame}")
        try:
            return unpackb(frame)
        except WireError as error:
            self.close()
            raise ServerError(f"the policy server at {self.url} sent a frame that is not openpi's format: "
                              f"{error}") from None

    def close(self) -> None:
        self.closed = True
        self.socket.close()


def _reason(error: BaseException) -> str:
    if isinstance(error, ConnectionClosed):
        for frame, who in ((error.rcvd, "the server"), (error.sent, "this client")):
            if frame is not None:
                return f"{who} closed it: close code {frame.code}{': ' + frame.reason if frame.reason else ''}"
        return "the connection dropped"
    return " ".join(str(error).split()) or type(error).__name__


class RemotePredictor:
    """A policy server's backbone as a ``ChunkPredictor`` (``policies.load`` wraps it in a ``ChunkBroker``)."""

    name = "remote"

    def __init__(self, url: str, *, api_key: str | None = None, connect_timeout: float = CONNECT_TIMEOUT,
                 reply_timeout: float = REPLY_TIMEOUT):
        check_url(url)
        self.url = url
        self._headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self._timeouts = (connect_timeout, reply_timeout)
        self._connections: list[_Connection] = []
        self._episodes: weakref.WeakKeyDictionary[DecodingMethod, _Episode] = weakref.WeakKeyDictionary()
        self._ids = itertools.count()
        self._session = uuid.uuid4().hex[:8]
        first = self._open()
        self.metadata = first.metadata
        self._connections.append(first)
        self.scale = CAPABILITY in (self.metadata.get("capabilities") or [])
        served = [str(self.metadata[k]) for k in ("policy", "checkpoint") if self.metadata.get(k) is not None]
        self.checkpoint = url if not served else f"{url} ({' '.join(served)})"

    def _open(self) -> _Connection:
        return _Connection(self.url, self._headers, *self._timeouts)

    # ------------------------------------------------------------------------------------ the ChunkPredictor API
    def new_executor(self) -> ChunkExecutor:
        spec = self.metadata.get("chunk_execution")
        if isinstance(spec, dict):
            return executor_from_wire(spec)
        return ActionQueue(int(self.metadata.get("action_horizon") or 1))  # an openpi server: its own horizon

    def vision_attention_modules(self) -> list[nn.Module]:
        return []  # the vision tower is on the server; the server applies each episode's γ

    def token_loop(self, observations: Sequence[Observation]) -> Callable[[BatchChooser], list[list[int]]]:
        raise NotImplementedError("a remote policy's token loop runs on its server; use predict_chunks")

    def predict_chunks(self, observations: Sequence[Observation], methods: Sequence[DecodingMethod] | None = None
                       ) -> ChunkPrediction:
        """One request per observation, all sent before any reply is read (the server batches them)."""
        methods = methods_for(observations, methods)
        if not self.scale and any(m.name != "greedy" for m in methods):
            raise ServerError(f"the policy server at {self.url} offers no SCALE (its metadata lists no '{CAPABILITY}' "
                              f"capability), so it decodes its own way: run --method greedy against it")
        episodes = [self._episode(method) for method in methods]
        if len({id(e.connection) for e in episodes}) != len(episodes):
            raise ValueError("two episodes of one call share a connection")
        try:
            for observation, method, episode in zip(observations, methods, episodes, strict=True):
                episode.connection.send(self._request(observation, method, episode))
            replies = [episode.connection.receive() for episode in episodes]
        except ServerError:
            self._drop(episodes)
            raise
        return self._prediction(replies)

    # ------------------------------------------------------------------------------------------- the pieces
    def _episode(self, method: DecodingMethod) -> _Episode:
        """The method's episode on the server: a fresh one, on a connection no live episode uses, the first time the
        method is seen (a finished episode's method is garbage, so its connection is free again)."""
        if method not in self._episodes:
            self._connections = [c for c in self._connections if not c.closed]
            busy = {id(e.connection) for e in self._episodes.values()}
            free = [c for c in self._connections if id(c) not in busy]
            connection = free[0] if free else self._open()
            if not free:
                self._connections.append(connection)
            self._episodes[method] = _Episode(connection, f"{self._session}-{next(self._ids)}")
        return self._episodes[method]

    def _drop(self, episodes: list[_Episode]) -> None:
        """Closes the connections of a call that failed: their episodes' state is the server's, so they end here."""
        for method, episode in list(self._episodes.items()):
            if episode in episodes:
                episode.connection.close()
                del self._episodes[method]

    def _request(self, observation: Observation, method: DecodingMethod, episode: _Episode) -> dict[str, Any]:
        request: dict[str, Any] = {
            IMAGE_KEYS[0]: np.asarray(observation.image),
            STATE_KEY: np.asarray(observation.state),
            PROMPT_KEY: observation.instruction,
        }
        if self.scale:
            scale: dict[str, Any] = {"episode_id": episode.episode_id, "return": ["tokens"]}
            if not episode.started:
                name, params = method_to_wire(method)
                scale.update(reset=True, seed=int(method.generator.initial_seed()), method=name, params=params)
                episode.started = True
            request[SCALE_KEY] = scale
        return request

    def _prediction(self, replies: list[Any]) -> ChunkPrediction:
        chunks, traces, failed, ids = [], [], [], []
        for reply in replies:
            if not isinstance(reply, dict) or "actions" not in reply:
                raise ServerError(f"the policy server at {self.url} replied without 'actions'")
            scale = reply.get(SCALE_KEY) if self.scale else None
            if scale is not None:
                chunks.append(np.array(scale["actions"]))
                traces.append(trace_from_wire(scale))
                failed.append(bool(scale["decode_failed"]))
                ids.append([int(i) for i in scale["ids"]])
            else:
                chunks.append(np.array(reply["actions"], dtype=np.float64))
                traces.append(None)
                failed.append(False)
                ids.append([])
        shapes = {chunk.shape for chunk in chunks}
        if len(shapes) != 1 or len(next(iter(shapes))) != 2:
            raise ServerError(f"the policy server at {self.url} sent chunks of shapes {sorted(shapes)}; expected "
                              f"(H, D) each")
        return ChunkPrediction(np.stack(chunks), traces, failed, ids)

    def close(self) -> None:
        for connection in self._connections:
            connection.close()


def load(checkpoint: str, device: str = "cpu", dtype: str | None = None, *, api_key_env: str | None = None,
         connect_timeout: float = CONNECT_TIMEOUT, reply_timeout: float = REPLY_TIMEOUT) -> RemotePredictor:
    """Connects to the policy server at ``checkpoint`` (``ws://HOST:PORT``); ``device`` and ``dtype`` are the
    server's business and ignored here. ``api_key_env``: the environment variable holding the server's API key."""
    api_key = None
    if api_key_env is not None:
        api_key = os.environ.get(api_key_env)
        if not api_key:
            raise ServerError(f"policy_options.api_key_env = {api_key_env!r}: that environment variable is not set")
    return RemotePredictor(checkpoint, api_key=api_key, connect_timeout=connect_timeout, reply_timeout=reply_timeout)
