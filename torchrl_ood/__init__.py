"""torchrl-ood: out-of-distribution detection for RL agents, as a TorchRL plugin.

The top-level names load their module on first use (PEP 562), as TorchRL's own top-level package does: a bare
``import torchrl_ood`` costs next to nothing over ``import torchrl``, and ``from torchrl_ood import PEDM`` loads
what PEDM needs (``torchrl.envs`` included) but not scikit-learn, matplotlib or the env backends.
Subpackages (``torchrl_ood.envs``, ``torchrl_ood.trainers``, ...) are reachable as attributes the same way.

Example:
    >>> from torchrl_ood import PEDM, OODTransform
    >>> import torchrl_ood
    >>> torchrl_ood.envs.get_task("cartpole").horizon
    200
"""
import importlib

from torchrl_ood._version import __version__

# module -> the names it exports at the top level (each is documented on its module's page)
_EXPORTS = {
    "torchrl_ood.checkpoint": ["CheckpointError"],
    "torchrl_ood.detectors": ["BASELINES", "DEXTER", "DEXTERCusum", "EpisodeMeanRBF", "GaussianDetector", "GMMDetector",
                              "IsolationForestDetector", "KNNDetector", "LSTMDetector", "NotFittedError",
                              "OODDetector", "PEDM", "ResidualDetector", "RIQNDetector", "SCORE_TOLERANCE",
                              "SequentialDetector"],
    "torchrl_ood.fallback": ["DampingFallback", "FallbackPolicy", "HoldLastAction", "NeutralAction", "make_fallback",
                             "protect"],
    "torchrl_ood.hooks": ["OODEvalHook", "pedm_refitter"],
    "torchrl_ood.monitor": ["fit_monitor"],
    "torchrl_ood.transforms": ["ActionFactor", "ActionNoise", "ActionOffset", "ARObservationNoise", "ARStateNoise",
                               "BodyMassFactor", "ExternalForce", "InjectionSchedule", "OODTransform",
                               "PhysicsParameter", "ScheduledPerturbation", "SensorCalibration", "SensorDrift",
                               "SensorNoise", "SensorShutdown", "action_perturbations"],
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = ["__version__", *_MODULE_OF]


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is not None:
        value = getattr(importlib.import_module(module), name)
    else:
        try:
            value = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
