"""The SCALE core, knowing no model, simulator or file: ``types`` and ``traces`` (the records that cross the layers),
``vocab``, ``uncertainty``, ``decoding``, ``controller`` (uncertainty → vision-attention temperature), ``attention``,
``methods`` (greedy, the sampling baselines, SCALE) and ``policy`` (the protocol every adapter meets).

Imports torch, numpy and the standard library only, so every other package may build on it.
"""
