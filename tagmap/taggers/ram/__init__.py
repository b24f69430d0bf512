"""RAM and RAM++ (Recognize Anything) taggers in plain torch, loading the official checkpoints.

No upstream ``ram`` package, tokenizer or network: the Swin-L encoder, the tagging head and RAM++'s
description re-weighting are implemented here (``swin``, ``head``, ``model``) and verified against
reference outputs of the upstream code (tests/test_ram.py, docs/ram.md).
"""

from tagmap.taggers.ram.checkpoint import LoadReport, UnsafeCheckpointError, read_checkpoint
from tagmap.taggers.ram.model import RamArchitecture, RamModel
from tagmap.taggers.ram.tagger import RamPlusTagger, RamTagger, preprocess_image, read_tag_list, read_thresholds

__all__ = [
    "LoadReport",
    "RamArchitecture",
    "RamModel",
    "RamPlusTagger",
    "RamTagger",
    "UnsafeCheckpointError",
    "preprocess_image",
    "read_checkpoint",
    "read_tag_list",
    "read_thresholds",
]
