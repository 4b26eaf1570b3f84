"""The tasks of the suite: env id, backend, horizon and PEDM size of each (:func:`torchrl_ood.envs.make_env`
builds them).

Every task is a gymnasium-MuJoCo v5 id, our 3-D arm ``torchrl_ood/Reacher3D-v0`` (:mod:`torchrl_ood.envs.reacher3d`,
registered with gymnasium) or a dm-control (domain, task) pair, run at the paper's horizon.

Example:
    >>> from torchrl_ood.envs import get_task
    >>> get_task("halfcheetah").horizon
    1000
"""
from __future__ import annotations

from dataclasses import dataclass, field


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
        tags: the benchmarks the task belongs to (``"semantic"``, ``"sensor"``).
        module: for our own gymnasium envs, the module that registers ``env_id`` (imported by ``make_env``, so
            that importing the suite loads neither gymnasium nor MuJoCo).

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
    module: str | None = None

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
        # The paper's Reacher as it was: a seven-joint 3-D arm (observation 17, action 7), our own MJCF.
        Task("reacher3d", "torchrl_ood/Reacher3D-v0", "gym", 150, **_ARM, tags=("semantic", "sensor"),
             module="torchrl_ood.envs.reacher3d"),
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
