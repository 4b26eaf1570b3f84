"""The suite's domain randomisation: the semantic (and, on request, sensor) perturbations of a task, redrawn at
every episode.

For training robust policies (``torchrl-ood train-policy --randomise``). Each randomised scenario of the task
(by default the semantic ones: mass, action factor / offset / noise, force) is perturbed in an episode with
probability ``probability``; its magnitude ``m`` (in units of the task's *severe* scenario: ``m = 1`` is the
severe fault, ``m = 0`` nominal) is drawn uniformly from :data:`MAGNITUDES`, never within 15 % of ``|m| = 1``
(:data:`HELD_OUT`): the severe test magnitudes, and their mirror images, stay out of training. Ranges, as values
(cartpole, severe mass 1.5):

================  ==============  =============================================================
scenario          m range          drawn values on cartpole (InvertedPendulum-v5; severe in brackets)
================  ==============  =============================================================
body_mass         [-0.85, 1.5]     mass factor 0.575 .. 1.425 or 1.575 .. 1.75 (1.5)
action_factor     [-0.85, 1.5]     action factor 0.575 .. 1.425 or 1.575 .. 1.75 (1.5)
action_offset     [-1.5, 1.5]      offset of size 0 .. 0.17 or 0.23 .. 0.3, either sign (0.2)
action_noise      [0, 1.5]         noise std 0 .. 0.17 or 0.23 .. 0.3 (0.2)
force             [-1.5, 1.5]      force on the pole along x of size 0 .. 8.5 or 11.5 .. 15 N (-10 N)
================  ==============  =============================================================

The sensor scenarios (tasks with the sensor benchmark: cartpole, halfcheetah, hopper, ...) scale the severe fault by
its schedule's magnitude on a random third of the observation dims, redrawn per episode: ``sensor_noise`` (noise of
mean ``m`` mean and std ``m`` std), ``sensor_calibration`` (factor ``1 + m (f - 1)``) and ``sensor_drift`` (``m t /
c``) with ``m`` in [0, 1.5], ``sensor_shutdown`` (the reading ``(1 - m) x``) with ``m`` in [0, 1]: training never
sees a dead sensor, only readings attenuated by up to 85 %.

The perturbations act from the first step of the episode. They wrap the nominal env under one empty layer, as
:func:`make_env` does for a scenario, so a policy, a replay buffer or a monitor above see the policy's own action.

Example:
    >>> from torchrl_ood.envs.randomisation import make_randomised_env
    >>> env = make_randomised_env("cartpole", seed=0)
    >>> _ = env.rollout(5)
    >>> sorted(env.base_env.transform.magnitudes)
    ['action_factor', 'action_noise', 'action_offset', 'body_mass', 'force']
"""
from __future__ import annotations

import numpy as np
import torch
from torchrl.envs import Compose, EnvBase, TransformedEnv

from torchrl_ood.envs.scenarios import SEMANTIC_SCENARIOS, SENSOR_SCENARIOS, get_scenario
from torchrl_ood.envs.make import make_nominal
from torchrl_ood.envs.tasks import get_task
from torchrl_ood.transforms import (
    ActionFactor,
    ActionNoise,
    ActionOffset,
    BodyMassFactor,
    DomainRandomisation,
    ExternalForce,
    MagnitudeRange,
    RandomParameter,
)

__all__ = ["MAGNITUDES", "HELD_OUT", "randomisation", "make_randomised_env"]

#: Band of ``|m|`` never drawn in training: the severe test magnitude ``m = 1`` (and ``-1``) +- 15 %.
HELD_OUT = (0.85, 1.15)
#: Range of the magnitude ``m`` per scenario, in units of the task's severe scenario.
MAGNITUDES = {"body_mass": (-0.85, 1.5), "action_factor": (-0.85, 1.5), "action_offset": (-1.5, 1.5),
              "action_noise": (0.0, 1.5), "force": (-1.5, 1.5), "sensor_noise": (0.0, 1.5),
              "sensor_shutdown": (0.0, 1.0), "sensor_calibration": (0.0, 1.5), "sensor_drift": (0.0, 1.5)}


def _parameter(task: str, scenario: str, seed: int) -> RandomParameter:
    magnitudes, fault = MagnitudeRange(*MAGNITUDES[scenario], held_out=HELD_OUT), get_scenario(task, scenario, "severe")
    if scenario in SENSOR_SCENARIOS:  # the severe fault, always on, scaled by its schedule's magnitude m
        transform = fault.build(seed=seed + 1 + SENSOR_SCENARIOS.index(scenario))
        return RandomParameter(transform, "magnitude", 0.0, 1.0, magnitudes, scenario)
    severe = fault.parameters
    if scenario == "body_mass":
        return RandomParameter(BodyMassFactor(1.0), "factor", 1.0, float(severe["factor"]), magnitudes, scenario)
    if scenario == "action_factor":
        return RandomParameter(ActionFactor(1.0), "factor", torch.tensor(1.0), torch.tensor(severe["factor"]),
                               magnitudes, scenario)
    if scenario == "action_offset":
        return RandomParameter(ActionOffset(0.0), "offset", torch.tensor(0.0), torch.tensor(severe["offset"]),
                               magnitudes, scenario)
    if scenario == "action_noise":
        return RandomParameter(ActionNoise(0.0, seed=seed), "std", torch.tensor(0.0), torch.tensor(severe["std"]),
                               magnitudes, scenario)
    return RandomParameter(ExternalForce(severe["body"], np.zeros(6)), "force", np.zeros(6),
                           np.asarray(severe["force"], dtype=np.float64), magnitudes, scenario)


def randomisation(task: str, scenarios=SEMANTIC_SCENARIOS, probability: float = 0.5,
                  seed: int = 0) -> DomainRandomisation:
    """The :class:`~torchrl_ood.transforms.DomainRandomisation` of ``task`` over ``scenarios`` (semantic or sensor
    ones).

    Raises ``ValueError`` for a scenario that is not one of the task's semantic or sensor scenarios.

    Example:
        >>> randomisation("dm-cartpole", ["body_mass", "force"]).magnitudes
        {'body_mass': 0.0, 'force': 0.0}
    """
    get_task(task)
    scenarios = list(scenarios)
    bad = [s for s in scenarios if s not in MAGNITUDES]
    if bad or not scenarios:
        raise ValueError(f"can randomise only the suite's semantic and sensor scenarios ({', '.join(MAGNITUDES)}), "
                         f"got {bad or 'none'}")
    for s in scenarios:
        get_scenario(task, s, "severe")  # the task must have it
    return DomainRandomisation(*[_parameter(task, s, seed) for s in scenarios], probability=probability, seed=seed)


def make_randomised_env(task: str, scenarios=SEMANTIC_SCENARIOS, probability: float = 0.5, seed: int = 0,
                        device: str = "cpu") -> EnvBase:
    """``task``'s env with :func:`randomisation` under one empty outer layer (reach it as ``env.base_env.transform``).

    Example:
        >>> env = make_randomised_env("hopper", ["force"], probability=1.0, seed=3)
        >>> _ = env.reset()
        >>> 0.0 < abs(env.base_env.transform.magnitudes["force"]) <= 1.5
        True
    """
    nominal = make_nominal(get_task(task), device)
    randomised = TransformedEnv(nominal, randomisation(task, scenarios, probability, seed), auto_unwrap=False)
    env = TransformedEnv(randomised, Compose(), auto_unwrap=False)
    env.set_seed(seed)
    return env
