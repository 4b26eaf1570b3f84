"""Perturbation transforms: out-of-distribution on demand, switched on mid-episode, with ground-truth labels.

Every perturbation is a TorchRL :class:`~torchrl.envs.transforms.Transform` driven by one
:class:`InjectionSchedule`: it is inactive for the transitions ``t < onset`` of an episode and active for every
transition ``t >= onset`` (``t`` counts the steps since the sub-env's last reset, from 0). Each one writes the
ground truth ``("next", "ood_label")`` (bool, ``[*batch, 1]``): ``True`` exactly for the transitions it affects;
reset writes ``False``. Several perturbations on one env OR their labels.

One module per family, as TorchRL splits its transforms: ``schedule`` (:class:`InjectionSchedule`), ``base``
(:class:`ScheduledPerturbation`), ``action``, ``physics``, ``sensor`` and ``ar_noise`` (time-correlated noise).

Composition rule: a perturbation wraps the env *under* the OOD monitor, in its own ``TransformedEnv``, so the
monitor and the rollout keep the policy's own action while the physics receives the perturbed one::

    env = TransformedEnv(TransformedEnv(base, ActionOffset(0.2)), OODTransform(detector), auto_unwrap=False)

Physics perturbations (:class:`BodyMassFactor`, :class:`ExternalForce`, :class:`PhysicsParameter`) edit the
MuJoCo model / data of one GymEnv or DMControlEnv. The workers of a ``ParallelEnv`` hold pickled copies of their
env, so put a physics perturbation inside each worker's env factory (``ParallelEnv(2, lambda: TransformedEnv(
make_base(), BodyMassFactor(1.5)))``); appending one to a batched env raises an error that says so. Give each
worker its own ``seed`` if the workers should draw different onsets.

Example:
    >>> from torchrl.envs import GymEnv, TransformedEnv
    >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), ActionOffset(0.2, schedule=InjectionSchedule(step=10)))
    >>> td = env.rollout(20)
    >>> td["next", "ood_label"][:, 0].nonzero()[0].item()
    10
"""
from torchrl_ood.transforms.perturbations import action, ar_noise, base, physics, schedule, sensor
from torchrl_ood.transforms.perturbations.action import ActionFactor, ActionNoise, ActionOffset, action_perturbations
from torchrl_ood.transforms.perturbations.ar_noise import ARObservationNoise, ARProcess, ARStateNoise
from torchrl_ood.transforms.perturbations.base import ScheduledPerturbation
from torchrl_ood.transforms.perturbations.physics import (
    BodyMassFactor,
    ExternalForce,
    PhysicsParameter,
    PhysicsPerturbation,
    mujoco_physics,
)
from torchrl_ood.transforms.perturbations.schedule import InjectionSchedule
from torchrl_ood.transforms.perturbations.sensor import SensorCalibration, SensorDrift, SensorNoise, SensorShutdown

# one list of names: each family module's own __all__
__all__ = [*schedule.__all__, *base.__all__, *action.__all__, *physics.__all__, *sensor.__all__, *ar_noise.__all__]
