"""OOD detectors: PEDM and the baselines, all sharing the :class:`OODDetector` contract."""
from torchrl_ood.detectors.base import NotFittedError, OODDetector
from torchrl_ood.detectors.pedm import PEDM

__all__ = ["NotFittedError", "OODDetector", "PEDM"]
