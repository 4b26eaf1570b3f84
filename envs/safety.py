"""The unsafe event of each task, and a transform that records when it first happens in an episode.

An episode's *unsafe event* is the moment the controlled body reaches a state the task treats as a failure:

- **cartpole** (InvertedPendulum-v5), **hopper**, **walker2d**, **ant**: the env's own termination (``terminated``,
  not the time limit): the pole beyond 0.2 rad, the walker unhealthy (fallen, torso out of its height / angle
  range, or a non-finite state). It is computed by gymnasium from the true state, so sensor faults do not hide it.
- **dm-cartpole** (cartpole/balance, which never terminates): the pole more than :data:`DM_CARTPOLE_ANGLE`
  = 0.5 rad (29 degrees) from upright, read from the observation (``atan2(sin, cos)`` of the pole angle;
  the task has no sensor scenarios, so the observation is the true state). Nominal episodes of the shipped
  policy stay below 0.16 rad; a fallen pole swings to pi.
- The other tasks (halfcheetah, pusher, reacher, dm-cheetah, dm-reacher) have no unsafe event: a failure there
  is a low return, not a state.

Example:
    >>> from torchrl_ood.envs import make_env
    >>> env = make_env("cartpole", seed=0).append_transform(UnsafeTracker("cartpole"))
    >>> td = env.rollout(200)  # random actions: the pole falls within a few steps
    >>> bool(td[-1]["next", "unsafe"]), int(td[-1]["next", "unsafe_at"]) == td.shape[0]
    (True, True)
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from torchrl_ood.envs.tasks import get_task

__all__ = ["DM_CARTPOLE_ANGLE", "UNSAFE_EVENTS", "has_unsafe_event", "is_unsafe", "UnsafeTracker"]

#: dm-cartpole's unsafe pole angle (rad from upright).
DM_CARTPOLE_ANGLE = 0.5
#: task -> how its unsafe event is defined (the docs print this).
UNSAFE_EVENTS = {
    "cartpole": "termination: |pole angle| > 0.2 rad",
    "hopper": "termination: unhealthy (fallen)",
    "walker2d": "termination: unhealthy (fallen)",
    "ant": "termination: unhealthy",
    "dm-cartpole": f"|pole angle| > {DM_CARTPOLE_ANGLE} rad (no termination in dm-control)",
}


def has_unsafe_event(task: str) -> bool:
    """Whether ``task`` defines an unsafe event (see the module docstring).

    Example:
        >>> has_unsafe_event("dm-cartpole"), has_unsafe_event("pusher")
        (True, False)
    """
    get_task(task)
    return task in UNSAFE_EVENTS


def is_unsafe(task: str, next_tensordict: TensorDictBase) -> torch.Tensor:
    """Bool ``[*batch]``: is the state reached by this step unsafe? (All False for tasks without an event.)

    Example:
        >>> from tensordict import TensorDict
        >>> step = TensorDict(observation=torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0]))  # pole horizontal
        >>> bool(is_unsafe("dm-cartpole", step))
        True
    """
    batch = next_tensordict.batch_size
    if task == "dm-cartpole":
        obs = next_tensordict.get("observation")
        return torch.atan2(obs[..., 2], obs[..., 1]).abs() > DM_CARTPOLE_ANGLE
    if task in UNSAFE_EVENTS:
        return next_tensordict.get("terminated").reshape(batch).bool()
    return torch.zeros(batch, dtype=torch.bool)


class UnsafeTracker(Transform):
    """Writes ``("next", "unsafe")`` (bool ``[1]``: this step reached an unsafe state), ``("next",
    "unsafe_at")`` (int64 ``[1]``: the step count, from 1, of the episode's first unsafe step; -1 while none) and
    ``("next", "tracked_steps")`` (the step count).

    For one (unbatched) env; inside each worker's factory for batched envs. Steps taken inside ``env.step`` by a
    transform above it (TorchRL's ``ConditionalPolicySwitch``) are counted too, so ``unsafe_at`` is exact where
    the rollout does not see every step.

    Args:
        task: the task whose unsafe event is tracked (see :func:`is_unsafe`).

    Example:
        >>> from torchrl_ood.envs import make_env
        >>> env = make_env("dm-cartpole", seed=0).append_transform(UnsafeTracker("dm-cartpole"))
        >>> env.rollout(5)["next", "unsafe_at"].flatten().tolist()
        [-1, -1, -1, -1, -1]
    """

    def __init__(self, task: str):
        super().__init__(in_keys=[], out_keys=["unsafe", "unsafe_at", "tracked_steps"])
        get_task(task)
        self.task = task

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if tensordict_reset.batch_size:
            raise TypeError("UnsafeTracker tracks one env: put it in each worker's env factory of a batched env")
        tensordict_reset.set("unsafe", torch.zeros(1, dtype=torch.bool))
        tensordict_reset.set("tracked_steps", torch.zeros(1, dtype=torch.int64))
        return tensordict_reset.set("unsafe_at", torch.full((1,), -1, dtype=torch.int64))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # carried in the data (not in the transform), so steps taken from a nested env.step count the same way
        steps = tensordict.get("tracked_steps") + 1
        unsafe = is_unsafe(self.task, next_tensordict).reshape(1)
        at = tensordict.get("unsafe_at")
        at = torch.where((at < 0) & unsafe, steps, at)
        next_tensordict.set("unsafe", unsafe)
        next_tensordict.set("tracked_steps", steps)
        return next_tensordict.set("unsafe_at", at)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, dtype in (("unsafe", torch.bool), ("unsafe_at", torch.int64), ("tracked_steps", torch.int64)):
            observation_spec[key] = Unbounded(shape=(1,), dtype=dtype, device=observation_spec.device)
        return observation_spec
