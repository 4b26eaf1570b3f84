"""The tasks of the suite and the one function that builds any of them as a TorchRL env.

Every task is a gymnasium-MuJoCo v5 id or a dm-control (domain, task) pair, run at the paper's horizon. The
built env always exposes a float32 ``"observation"`` vector, whatever the backend, so detectors, policies and
perturbations see the same keys everywhere.

Example:
    >>> from torchrl_ood.envs import make_env
    >>> env = make_env("halfcheetah", seed=0)
    >>> env.rollout(3)["next", "observation"].shape
    torch.Size([3, 17])
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torchrl.envs import Compose, DMControlEnv, DoubleToFloat, EnvBase, GymEnv, StepCounter, TransformedEnv

from torchrl_ood.envs.observation import observation_vector
from torchrl_ood.envs.quiet import quiet_upstream_warnings
from torchrl_ood.transforms.perturbations import InjectionSchedule


@dataclass(frozen=True)
class Task:
    """One task of the suite.

    Attributes:
        name: the suite's short name (``"halfcheetah"``).
        env_id: gymnasium id (``"HalfCheetah-v5"``) or dm-control ``"domain/task"`` (``"cartpole/balance"``).
        backend: ``"gym"`` or ``"dm_control"``.
        horizon: episode length used everywhere (the paper's horizon where the paper has the task).
        pedm_hidden: hidden layer widths of PEDM's members for this task (docs/paper-parameters.md).
        pedm_weight_decay: L2 coefficients from the first to the last layer (docs/paper-parameters.md).

    Example:
        >>> from torchrl_ood.envs import get_task
        >>> task = get_task("halfcheetah")
        >>> task.env_id, task.horizon, task.pedm_kwargs()["hidden"]
        ('HalfCheetah-v5', 1000, (200, 200, 200, 200))
    """

    name: str
    env_id: str
    backend: str
    horizon: int
    pedm_hidden: tuple[int, ...] = (200, 200, 200, 200)
    pedm_weight_decay: tuple[float, float] = (2.5e-5, 1e-4)
    tags: tuple[str, ...] = field(default=())

    def pedm_kwargs(self) -> dict:
        """The PEDM constructor arguments the paper used for this kind of task."""
        return {"hidden": self.pedm_hidden, "weight_decay": self.pedm_weight_decay}


_LOCOMOTION = dict(pedm_hidden=(200, 200, 200, 200), pedm_weight_decay=(2.5e-5, 1e-4))
_ARM = dict(pedm_hidden=(200, 200, 200), pedm_weight_decay=(2.5e-4, 7.5e-4))
_CARTPOLE = dict(pedm_hidden=(500, 500, 500), pedm_weight_decay=(1e-4, 5e-4))

TASKS: dict[str, Task] = {
    t.name: t
    for t in [
        # The paper's semantic-perturbation suite (Tables 1, 2, 4, 5).
        Task("cartpole", "InvertedPendulum-v5", "gym", 200, **_CARTPOLE, tags=("semantic", "sensor")),
        Task("halfcheetah", "HalfCheetah-v5", "gym", 1000, **_LOCOMOTION, tags=("semantic", "sensor")),
        Task("pusher", "Pusher-v5", "gym", 150, **_ARM, tags=("semantic",)),
        Task("reacher", "Reacher-v5", "gym", 150, **_ARM, tags=("semantic",)),
        # dm-control counterparts.
        Task("dm-cartpole", "cartpole/balance", "dm_control", 200, **_CARTPOLE, tags=("semantic",)),
        Task("dm-cheetah", "cheetah/run", "dm_control", 1000, **_LOCOMOTION, tags=("semantic",)),
        Task("dm-reacher", "reacher/hard", "dm_control", 150, **_ARM, tags=("semantic",)),
        # The sensor-noise benchmark (Table 3) beyond the tasks above.
        Task("hopper", "Hopper-v5", "gym", 1000, **_LOCOMOTION, tags=("semantic", "sensor")),
        Task("walker2d", "Walker2d-v5", "gym", 1000, **_LOCOMOTION, tags=("sensor",)),
        Task("ant", "Ant-v5", "gym", 1000, **_LOCOMOTION, tags=("sensor",)),
    ]
}


def get_task(name: str) -> Task:
    """Return the :class:`Task` called ``name``; an unknown name raises ``ValueError`` listing the valid ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}") from None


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
    from torchrl_ood.envs.scenarios import get_scenario  # the scenario table imports this module

    task = get_task(task) if isinstance(task, str) else task
    spec = None
    if scenario not in (None, "nominal"):
        spec = get_scenario(task.name, scenario, severity)  # bad names fail before any env is built
    env = _make_nominal(task, device)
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


def _make_nominal(task: Task, device: str) -> EnvBase:
    with quiet_upstream_warnings():  # two upstream messages, once per env built: see torchrl_ood.envs.quiet
        if task.backend == "gym":
            base = GymEnv(task.env_id, max_episode_steps=task.horizon, device=device)
            return TransformedEnv(base, DoubleToFloat(), auto_unwrap=False)
        domain, name = task.env_id.split("/")
        base = DMControlEnv(domain, name, device=device)
    env = TransformedEnv(base, observation_vector(base), auto_unwrap=False)
    env.transform.append(StepCounter(max_steps=task.horizon))
    return env
