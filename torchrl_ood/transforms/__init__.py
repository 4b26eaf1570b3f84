"""TorchRL transforms: OOD monitoring and perturbations."""
from torchrl_ood.transforms import ood, perturbations, randomise
from torchrl_ood.transforms.ood import OODTransform
from torchrl_ood.transforms.perturbations import (
    ActionFactor,
    ActionNoise,
    ActionOffset,
    ARObservationNoise,
    ARProcess,
    ARStateNoise,
    BodyMassFactor,
    ExternalForce,
    InjectionSchedule,
    PhysicsParameter,
    PhysicsPerturbation,
    ScheduledPerturbation,
    SensorCalibration,
    SensorDrift,
    SensorNoise,
    SensorShutdown,
    action_perturbations,
    mujoco_physics,
)
from torchrl_ood.transforms.randomise import DomainRandomisation, MagnitudeRange, RandomParameter

# one list of names: each module's own __all__
__all__ = [*ood.__all__, *perturbations.__all__, *randomise.__all__]
