"""π0-FAST (PaliGemma + FAST action tokens) for the SIMPLER-WidowX Bridge tasks, in PyTorch on transformers.

``load(checkpoint, device, dtype)`` gives the backbone, a ``ChunkPredictor`` (from a LeRobot ``pi0_fast`` folder, a
plain PaliGemma folder, an openpi checkpoint or its conversion, a hub id, or "tiny"); ``FASTTokenizer`` is the action
tokenizer on its own.
"""

from policies.pi0fast.configuration import Pi0FastConfig
from policies.pi0fast.fast_tokenizer import FASTCounts, FASTTokenizer
from policies.pi0fast.loading import load
from policies.pi0fast.policy import DEFAULT_CHECKPOINT, Pi0FastPolicy

__all__ = ["DEFAULT_CHECKPOINT", "FASTCounts", "FASTTokenizer", "Pi0FastConfig", "Pi0FastPolicy", "load"]
