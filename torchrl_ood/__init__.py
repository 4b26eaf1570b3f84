"""torchrl-ood: out-of-distribution detection for RL agents, as a TorchRL plugin.

Example:
    >>> from torchrl_ood import PEDM, OODTransform
"""
from torchrl_ood._version import __version__
from torchrl_ood.checkpoint import CheckpointError
from torchrl_ood.detectors import NotFittedError, OODDetector, PEDM, SequentialDetector
from torchrl_ood.transforms.ood import OODTransform

__all__ = ["__version__", "CheckpointError", "NotFittedError", "OODDetector", "OODTransform", "PEDM", "SequentialDetector"]
