"""simpler_scale: SIMPLER-WidowX evaluation of autoregressive VLA policies, and the SCALE test-time method.

The core (``uncertainty``, ``decoding``, ``scale``, ``methods``, ``attention``, ``ensemble``) is pure torch/numpy and
knows no model; ``envs`` and ``policies`` meet it through the plain types in ``simpler_scale.core.types``.
"""

__version__ = "0.1.0"
