"""The method state a server keeps: one decoding method object per (connection, episode), as the evaluation worker
keeps one per episode in-process, so an episode's uncertainty history and sampler are its own whatever else the
server is serving. An episode starts anew on ``reset``, on an episode id the connection has not used, and on a new
connection; a plain openpi request belongs to its connection's own running episode (``None``)."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from typing import Any

from simpler_scale.core.errors import UserError
from simpler_scale.core.methods import DecodingMethod
from simpler_scale.serving.requests import Request, RequestError

MAX_EPISODES_PER_CONNECTION = 256
"""Episodes a connection keeps; the least recently used is forgotten beyond (a client plays a few at a time)."""

MethodBuilder = Callable[[str, dict[str, Any]], DecodingMethod]
"""``build(name, params)``: the method ``name`` with the served backbone's parameters, ``params`` overriding them."""


class EpisodeStates:
    def __init__(self, build: MethodBuilder, methods: Sequence[str], *,
                 max_per_connection: int = MAX_EPISODES_PER_CONNECTION):
        if not methods:
            raise ValueError("a server offers at least one method")
        self.build, self.methods, self.max_per_connection = build, list(methods), max_per_connection
        self._states: dict[Hashable, OrderedDict[Any, DecodingMethod]] = {}

    @property
    def default_method(self) -> str:
        """What a plain openpi request decodes with."""
        return self.methods[0]

    def method_for(self, connection: Hashable, request: Request) -> DecodingMethod:
        """The request's episode's method, started (built and seeded) when the episode starts."""
        episodes = self._states.setdefault(connection, OrderedDict())
        key = request.episode_id
        if request.reset or key not in episodes:
            name = request.method or self.default_method
            if name not in self.methods:
                raise RequestError(f"method {name!r} is not served here; this server offers {', '.join(self.methods)}")
            try:
                method = self.build(name, request.params)
            except UserError as error:
                raise RequestError(str(error)) from None
            method.reset(request.seed)
            episodes.pop(key, None)
            episodes[key] = method
            while len(episodes) > self.max_per_connection:
                episodes.popitem(last=False)
        else:
            episodes.move_to_end(key)
        return episodes[key]

    def restart(self, connection: Hashable, episode_id: Any = None) -> None:
        """Forgets one episode of a connection (openpi's ``episode_start`` control message restarts its own)."""
        self._states.get(connection, {}).pop(episode_id, None)

    def close(self, connection: Hashable) -> None:
        self._states.pop(connection, None)

    def __len__(self) -> int:
        return sum(map(len, self._states.values()))
