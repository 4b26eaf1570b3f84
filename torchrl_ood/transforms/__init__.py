"""TorchRL transforms: OOD monitoring and perturbations."""
from torchrl_ood.transforms.ar_noise import ARObservationNoise, ARProcess, ARStateNoise
from torchrl_ood.transforms.ood import OODTransform
from torchrl_ood.transforms.perturbations import (
    ActionFactor,
    ActionNoise,
    ActionOffset,
    BodyMassFactor,
    ExternalForce,
    InjectionSchedule,
    PhysicsParameter,
    ScheduledPerturbation,
    SensorCalibration,
    SensorDrift,
    SensorNoise,
    SensorShutdown,
    action_perturbations,
    mujoco_physics,
)
from torchrl_ood.transforms.randomise import DomainRandomisation, MagnitudeRange, RandomParameter

__all__ = [
    "OODTransform",
    "InjectionSchedule",
    "ScheduledPerturbation",
    "ActionOffset",
    "ActionFactor",
    "ActionNoise",
    "action_perturbations",
    "BodyMassFactor",
    "ExternalForce",
    "PhysicsParameter",
    "SensorNoise",
    "SensorShutdown",
    "SensorCalibration",
    "SensorDrift",
    "mujoco_physics",
    "DomainRandomisation",
    "MagnitudeRange",
    "RandomParameter",
    "ARObservationNoise",
    "ARStateNoise",
    "ARProcess",
]
