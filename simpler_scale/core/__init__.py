"""The SCALE core, knowing no model, simulator or file: ``types`` and ``traces`` (the records that cross the layers),
``vocab``, ``uncertainty``, ``decoding``, ``controller`` (uncertainty → vision-attention temperature), ``attention``,
``methods`` (greedy, the sampling baselines, SCALE) and ``policy`` (the protocols: ``Policy``, ``reset`` and
``act_batch`` returning a ``StepOutput``, which every adapter meets; ``ChunkPredictor``, what a model-backed
backbone writes).

``errors`` holds ``UserError`` and ``RunFailure``, the bases of every layer's errors that end a command in one line.

Imports torch, numpy and the standard library only, so every other package may build on it.
"""
