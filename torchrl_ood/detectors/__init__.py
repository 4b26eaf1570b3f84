"""OOD detectors: PEDM and the baselines, all sharing the :class:`OODDetector` contract."""
from torchrl_ood.detectors.base import SCORE_TOLERANCE, NotFittedError, OODDetector
from torchrl_ood.detectors.baselines import BASELINES
from torchrl_ood.detectors.classical import GaussianDetector, GMMDetector, IsolationForestDetector, KNNDetector
from torchrl_ood.detectors.dexter import DEXTER, DEXTERCusum
from torchrl_ood.detectors.episode_mean_rbf import EpisodeMeanRBF
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.detectors.recurrent import LSTMDetector, RIQNDetector
from torchrl_ood.detectors.residual import ResidualDetector
from torchrl_ood.detectors.sequential import SequentialDetector

__all__ = ["BASELINES", "DEXTER", "DEXTERCusum", "EpisodeMeanRBF", "GaussianDetector", "GMMDetector",
           "IsolationForestDetector", "KNNDetector", "LSTMDetector", "NotFittedError", "OODDetector", "PEDM",
           "ResidualDetector", "RIQNDetector", "SCORE_TOLERANCE", "SequentialDetector"]
