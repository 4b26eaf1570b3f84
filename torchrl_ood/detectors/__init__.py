"""OOD detectors: PEDM and the baselines, all sharing the :class:`OODDetector` contract."""
