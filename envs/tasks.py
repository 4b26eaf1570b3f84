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

from torchrl.envs import CatTensors, Compose, DoubleToFloat, EnvBase, StepCounter, TransformedEnv


@dataclass(frozen=True)
class Task:
    """One task of the suite.

    Attributes:
        name: the suite's short name (``"halfcheetah"``).
        env_id: gymnasium id (``"HalfCheetah-v5"``) or dm-control ``"domain/task"`` (``"cartpole/balance"``).
        backend: ``"gym"`` or ``"dm_control"``.
        horizon: episode length used everywhere (the paper's horizon where the paper has the task).
        pedm_hidden: hidden layer widths of PEDM's members for this task (paper-parameters.md).
        pedm_weight_decay: L2 coefficients from the first to the last layer (paper-parameters.md).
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
        Task("hopper", "Hopper-v5", "gym", 1000, **_LOCOMOTION, tags=("sensor",)),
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


def make_env(task: str | Task, seed: int | None = None, device: str = "cpu") -> EnvBase:
    """Build the nominal TorchRL env of ``task`` with a float32 ``"observation"`` and the task's horizon.

    Physics is reached through ``env.base_env`` (the GymEnv / DMControlEnv). Perturbations wrap the result.
    """
    task = get_task(task) if isinstance(task, str) else task
    if task.backend == "gym":
        from torchrl.envs import GymEnv

        base = GymEnv(task.env_id, max_episode_steps=task.horizon, device=device)
        env = TransformedEnv(base, DoubleToFloat(), auto_unwrap=False)
    else:
        from torchrl.envs import DMControlEnv

        domain, name = task.env_id.split("/")
        base = DMControlEnv(domain, name, device=device)
        obs_keys = [k for k in base.observation_spec.keys() if k != "pixels"]
        env = TransformedEnv(
            base,
            Compose(
                CatTensors(in_keys=obs_keys, out_key="observation"),
                DoubleToFloat(),
                StepCounter(max_steps=task.horizon),
            ),
            auto_unwrap=False,
        )
    if seed is not None:
        env.set_seed(seed)
    return env

