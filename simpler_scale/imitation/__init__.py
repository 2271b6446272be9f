"""Imitation learning: a small SpatialVLA cloned from the scripted expert, so success rates exist offline.

``demos`` plays noisy expert demonstrations on held-out layouts into a ``dataset`` folder; ``training`` fits the
SpatialVLA architecture to it with the real action tokenisation and writes an official-layout checkpoint. Of the
project it imports core, results, envs and policies (as the evaluation does); the entry points are
``python -m simpler_scale.demos`` and ``python -m simpler_scale.train``.
"""
