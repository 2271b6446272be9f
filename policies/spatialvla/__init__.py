"""SpatialVLA (IPEC-COMMUNITY/spatialvla-4b-*) ported to transformers 5.x modules: loads the official safetensors
checkpoints without remote code and reproduces the original inference (see tests/policies/test_spatialvla_parity.py)."""

from policies.spatialvla.loading import load
from policies.spatialvla.policy import DEFAULT_CHECKPOINT, SpatialVLAPolicy

__all__ = ["DEFAULT_CHECKPOINT", "SpatialVLAPolicy", "load"]
