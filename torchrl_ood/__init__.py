"""torchrl-ood: out-of-distribution detection for RL agents, as a TorchRL plugin.

Example:
    >>> from torchrl_ood import PEDM, OODTransform
"""
from torchrl_ood._version import __version__
from torchrl_ood.checkpoint import CheckpointError
from torchrl_ood.detectors import BASELINES, GaussianDetector, GMMDetector, IsolationForestDetector, KNNDetector, \
    LSTMDetector, RIQNDetector
from torchrl_ood.detectors import DEXTER, SCORE_TOLERANCE, DEXTERCusum, EpisodeMeanRBF, NotFittedError, OODDetector, \
    PEDM, ResidualDetector, SequentialDetector
from torchrl_ood.fallback import DampingFallback, FallbackPolicy, HoldLastAction, NeutralAction, make_fallback, protect
from torchrl_ood.hooks import OODEvalHook, pedm_refitter
from torchrl_ood.monitor import fit_monitor
from torchrl_ood.transforms import (ActionFactor, ActionNoise, ActionOffset, ARObservationNoise, ARStateNoise,
                                    BodyMassFactor, ExternalForce,
                                    InjectionSchedule, OODTransform, PhysicsParameter, ScheduledPerturbation,
                                    SensorCalibration, SensorDrift, SensorNoise, SensorShutdown, action_perturbations)

__all__ = ["__version__", "BASELINES", "DEXTER", "DEXTERCusum", "EpisodeMeanRBF", "CheckpointError", "GaussianDetector",
           "GMMDetector", "IsolationForestDetector",
           "KNNDetector", "LSTMDetector", "NotFittedError", "OODDetector", "OODTransform", "PEDM", "ResidualDetector",
           "RIQNDetector", "SCORE_TOLERANCE", "SequentialDetector",
           "FallbackPolicy", "NeutralAction", "HoldLastAction", "DampingFallback", "make_fallback", "protect",
           "OODEvalHook", "pedm_refitter", "fit_monitor",
           "ActionFactor", "ActionNoise", "ActionOffset", "BodyMassFactor", "ExternalForce", "InjectionSchedule",
           "PhysicsParameter", "ScheduledPerturbation", "SensorCalibration", "SensorDrift", "SensorNoise",
           "SensorShutdown", "action_perturbations", "ARObservationNoise", "ARStateNoise"]
