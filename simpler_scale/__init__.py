"""simpler_scale: SIMPLER-WidowX Bridge evaluation of autoregressive VLA policies, and the SCALE test-time method.

Imports point one way: ``core`` imports no project package; ``envs``, ``policies``, ``results`` import ``core``;
``evaluation`` imports those four; ``analysis`` only ``results``. The entry points (``run``, ``sweep``, ``compare``,
``analyze``, ``bench``) may import anything; nothing imports them. This file imports nothing: importing any
subpackage runs it.
"""

__version__ = "0.1.0"
