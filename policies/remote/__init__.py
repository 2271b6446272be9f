"""A policy served by ``python -m simpler_scale.serve`` (or any openpi websocket server), driven as a local one:
``--policy remote --checkpoint ws://HOST:PORT``. ``wire`` is openpi's msgpack-numpy format, ``protocol`` the request
and reply vocabulary the server shares, ``client`` the ``ChunkPredictor`` whose model calls are requests."""

from policies.remote.client import RemotePredictor, ServerError, load, probe

__all__ = ["RemotePredictor", "ServerError", "check_checkpoint", "load"]


def check_checkpoint(checkpoint: str | None) -> None:
    """A remote checkpoint is the websocket URL of a server that answers there (asked before a run claims a folder,
    so a refused server ends the command with nothing written)."""
    probe(checkpoint)
