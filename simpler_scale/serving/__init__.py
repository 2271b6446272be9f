"""Policies as servers (``python -m simpler_scale.serve``): openpi's websocket protocol plus SCALE.

``server`` (the asyncio websocket server: metadata on connect, alternating frames, text-frame errors, ``/healthz``,
the API key), ``requests`` (what a request frame must hold), ``episodes`` (the method state per connection and
episode), ``batcher`` (dynamic batching across connections, the model call off the event loop). The wire codec and
the request vocabulary are ``policies.remote``'s, which the client side shares. Imports ``simpler_scale.core`` and
``policies`` only.
"""
