"""OOD detectors: PEDM and the baselines, all sharing the :class:`OODDetector` contract."""
from torchrl_ood.detectors.base import NotFittedError, OODDetector
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.detectors.sequential import SequentialDetector

__all__ = ["NotFittedError", "OODDetector", "PEDM", "SequentialDetector"]
