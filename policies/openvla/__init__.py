"""OpenVLA (``openvla/openvla-7b``: Prismatic DINOv2 + SigLIP, Llama-2) ported to plain torch and transformers'
Llama: loads the published safetensors layout without remote code and reproduces the original inference and the
SCALE authors' OpenVLA SCALE (see tests/policies/test_openvla_parity.py)."""

from policies.openvla.loading import load
from policies.openvla.policy import DEFAULT_CHECKPOINT, OpenVLAPolicy

__all__ = ["DEFAULT_CHECKPOINT", "OpenVLAPolicy", "load"]
