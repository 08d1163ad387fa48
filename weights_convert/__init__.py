"""Torch-free conversion of the published PyTorch checkpoints into jaxface weights directories."""

from weights_convert.torch_reader import (
    CheckpointError,
    UnsafeCheckpointError,
    extract_state_dict,
    load_checkpoint,
)

__all__ = ["CheckpointError", "UnsafeCheckpointError", "extract_state_dict", "load_checkpoint"]
