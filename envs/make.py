"""The one function that builds any task of the suite as a TorchRL env, nominal or perturbed by a scenario.

The built env always exposes a float32 ``"observation"`` vector, whatever the backend, so detectors, policies and
perturbations see the same keys everywhere.

Example:
    >>> from torchrl_ood.envs import make_env
    >>> env = make_env("halfcheetah", seed=0)
    >>> env.rollout(3)["next", "observation"].shape
    torch.Size([3, 17])
"""
from __future__ import annotations

import importlib

import torch
from torchrl.envs import Compose, DMControlEnv, DoubleToFloat, EnvBase, GymEnv, StepCounter, TransformedEnv

from torchrl_ood.envs.observation import observation_vector
from torchrl_ood.envs.quiet import quiet_upstream_warnings
from torchrl_ood.envs.scenarios import get_scenario
from torchrl_ood.envs.tasks import Task, get_task
from torchrl_ood.transforms.perturbations import InjectionSchedule


class ReseedingEnv(TransformedEnv):
    """The outer layer of a perturbed :func:`make_env` env: ``set_seed(s)`` also reseeds every perturbation below it
    (TorchRL's ``TransformedEnv.set_seed`` seeds only the base env), so two rollouts after the same ``set_seed``
    are equal.

    Example:
        >>> env = make_env("cartpole", "action_noise", "severe", seed=0, injection=2)
        >>> runs = []
        >>> for _ in range(2):
        ...     _ = env.set_seed(3); _ = torch.manual_seed(0)
        ...     runs.append(env.rollout(5, break_when_any_done=False)["next", "observation"])
        >>> bool((runs[0] == runs[1]).all())
        True
    """

    def set_seed(self, seed: int | None = None, static_seed: bool = False):
        out = super().set_seed(seed, static_seed=static_seed)
        if seed is not None:
            env = self
            while isinstance(env, TransformedEnv):
                transforms = env.transform.transforms if isinstance(env.transform, Compose) else [env.transform]
                for transform in transforms:
                    if hasattr(transform, "reseed"):
                        transform.reseed(seed)
                env = env.base_env
        return out


def make_env(
    task: str | Task,
    scenario: str | None = None,
    severity: str = "severe",
    seed: int | None = None,
    injection: int | InjectionSchedule | None = None,
    device: str = "cpu",
) -> EnvBase:
    """Build ``task`` as a TorchRL env: nominal, or perturbed by one scenario of the suite from its injection step.

    The env exposes a float32 ``"observation"`` and runs at the task's horizon; physics is reached through
    ``env.base_env`` (the GymEnv / DMControlEnv) of the nominal env, or :func:`torchrl_ood.transforms.mujoco_physics`.

    With a ``scenario`` (see :func:`list_scenarios`), the perturbation wraps the nominal env in its own
    ``TransformedEnv`` and the returned env is one more (empty) layer above it: whatever you append to it (an
    ``OODTransform``) sees the policy's own action and the (possibly corrupted) observation, never the
    perturbed action, and ``("next", "ood_label")`` holds the ground truth.

    Args:
        task: a task name (see ``TASKS``) or a :class:`Task`.
        scenario: ``None`` (or ``"nominal"``) for the nominal env, else a scenario name (``"force"``, ...).
        severity: ``"minor"`` or ``"severe"`` (sensor scenarios have the benchmark's single level, ``"severe"``).
        seed: seeds the env, the injection draws and the perturbation's noise.
        injection: ``None`` draws the onset uniformly in ``[2, horizon)`` per episode (the paper's protocol);
            an int fixes it; an :class:`InjectionSchedule` is used as given (e.g. with a magnitude).
        device: the env's device.

    Example:
        >>> env = make_env("halfcheetah", "force", "severe", seed=0, injection=100)
        >>> td = env.rollout(200)
        >>> td["next", "ood_label"].float().mean().item()
        0.5
    """
    if scenario is not None and not isinstance(scenario, str):
        raise TypeError(f"scenario must be a scenario name, got {scenario!r}; pass the seed as `seed=`")
    task = get_task(task) if isinstance(task, str) else task
    spec = None
    if scenario not in (None, "nominal"):
        spec = get_scenario(task.name, scenario, severity)  # bad names fail before any env is built
    env = make_nominal(task, device)
    if spec is not None:
        if isinstance(injection, InjectionSchedule):
            schedule = injection
        elif injection is None:
            schedule = InjectionSchedule(low=2, horizon=task.horizon, seed=seed)
        else:
            schedule = InjectionSchedule(step=int(injection))
        perturbed = TransformedEnv(env, spec.build(schedule, seed=seed), auto_unwrap=False)
        env = ReseedingEnv(perturbed, Compose(), auto_unwrap=False)
    elif injection is not None:
        raise ValueError("injection needs a scenario; the nominal env has nothing to inject")
    if seed is not None:
        env.set_seed(seed)
    return env


def make_nominal(task: Task, device: str, **env_kwargs) -> EnvBase:
    """The unperturbed env of ``task``: the gymnasium env (float32 observations, its time limit) or the dm-control
    env (one float32 ``"observation"`` vector, a ``StepCounter`` at the task's horizon), without an outer layer.
    ``env_kwargs`` go to ``GymEnv`` / ``DMControlEnv`` (e.g. ``terminate_when_unhealthy=False``).

    Example:
        >>> make_nominal(get_task("cartpole"), "cpu").rollout(3)["next", "observation"].shape
        torch.Size([3, 4])
    """
    if task.module is not None:
        importlib.import_module(task.module)  # registers the task's own gymnasium env
    with quiet_upstream_warnings():  # two upstream messages, once per env built: see torchrl_ood.envs.quiet
        if task.backend == "gym":
            base = GymEnv(task.env_id, max_episode_steps=task.horizon, device=device, **env_kwargs)
            return TransformedEnv(base, DoubleToFloat(), auto_unwrap=False)
        domain, name = task.env_id.split("/")
        base = DMControlEnv(domain, name, device=device, **env_kwargs)
    env = TransformedEnv(base, observation_vector(base), auto_unwrap=False)
    env.transform.append(StepCounter(max_steps=task.horizon))
    return env
