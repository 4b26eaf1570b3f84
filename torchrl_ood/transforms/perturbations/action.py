"""Action perturbations: :class:`ActionOffset`, :class:`ActionFactor`, :class:`ActionNoise` and the paper's
combined fault :func:`action_perturbations`. They edit the action on its way to the env (the inverse path), so the
policy's own action stays in the rollout.

Example:
    >>> from torchrl.envs import GymEnv, TransformedEnv
    >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), ActionFactor(0.5, schedule=InjectionSchedule(step=2)))
    >>> env.rollout(4)["next", "ood_label"][:, 0].tolist()
    [False, False, True, True]
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded
from torchrl.envs.transforms import Compose

from torchrl_ood.transforms.perturbations.base import ScheduledPerturbation
from torchrl_ood.transforms.perturbations.schedule import InjectionSchedule, resolve_seed, scaled_factor

__all__ = ["ActionOffset", "ActionFactor", "ActionNoise", "action_perturbations"]


class _ActionPerturbation(ScheduledPerturbation):
    def __init__(self, *, action_key="action", clip: bool = True, schedule: InjectionSchedule | None = None):
        super().__init__(schedule=schedule, in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.action_key = action_key
        self.clip = clip

    def _init_state(self) -> None:
        super()._init_state()
        self._bounds = None  # (low, high) of the action spec, () if unbounded; read at the first step

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key, None)
        if action is None:
            if self.missing_tolerance:
                return tensordict
            raise KeyError(f"{type(self).__name__}: {self.action_key!r} not found in {tensordict}")
        if self._clock is None:
            raise RuntimeError(
                f"{type(self).__name__} perturbs the actions of environment steps and has not seen a reset: append "
                "it to a TransformedEnv (it does not apply to stored data, e.g. in a replay buffer)"
            )
        active = self.active(tensordict.batch_size)
        mask = active.reshape(*active.shape, *([1] * (action.ndim - active.ndim))).to(action.device)
        perturbed = self._perturb_action(action)
        if self.clip:
            perturbed = self._clip(perturbed)
        tensordict.set(self.action_key, torch.where(mask, perturbed, action))
        return tensordict

    def _clip(self, action: torch.Tensor) -> torch.Tensor:
        if self._bounds is None:
            parent = self.parent
            spec = parent.full_action_spec[self.action_key] if parent is not None else None
            self._bounds = (spec.space.low, spec.space.high) if isinstance(spec, Bounded) else ()
        if not self._bounds:
            return action
        low, high = self._bounds
        return action.clamp(low.to(action.device), high.to(action.device))

    def set_container(self, container) -> None:
        super().set_container(container)
        parent = self.parent
        if parent is not None:
            shape = parent.full_action_spec[self.action_key].shape
            for name, value in self._parameters_to_check():
                try:
                    torch.broadcast_shapes(value.shape, shape)
                except RuntimeError:
                    raise ValueError(
                        f"{type(self).__name__}: {name} of shape {tuple(value.shape)} does not fit the action of "
                        f"shape {tuple(shape)}"
                    ) from None

    def _parameters_to_check(self) -> list[tuple[str, torch.Tensor]]:
        return []

    def _perturb_action(self, action: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class ActionOffset(_ActionPerturbation):
    """Adds a constant offset to the action sent to the env from the injection step on, then clips to the spec.

    Args:
        offset: scalar, or one value per action dimension.
        action_key: the action entry. clip: clip to the action spec's bounds (default ``True``).
        schedule: the :class:`InjectionSchedule` (default: from the first step).

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), ActionOffset(0.2, schedule=InjectionSchedule(step=5)))
        >>> td = env.rollout(10)
        >>> td["next", "ood_label"].sum().item()  # steps 5..9 perturbed; td["action"] is the policy's own
        5
    """

    def __init__(self, offset: float | Sequence[float], *, action_key="action", clip: bool = True,
                 schedule: InjectionSchedule | None = None):
        super().__init__(action_key=action_key, clip=clip, schedule=schedule)
        self.offset = torch.as_tensor(offset, dtype=torch.float32)
        if not torch.isfinite(self.offset).all():
            raise ValueError(f"ActionOffset: offset must be finite, got {self.offset.tolist()}")

    def _perturb_action(self, action):
        return action + self.magnitude * self.offset.to(action)

    def _parameters_to_check(self):
        return [("offset", self.offset)]

    def _describe(self):
        return f"offset={self.offset.tolist()}"


class ActionFactor(_ActionPerturbation):
    """Multiplies the action sent to the env by a factor from the injection step on, then clips to the spec.

    Args:
        factor: scalar, or one value per action dimension (``1`` is nominal).
        action_key, clip, schedule: as :class:`ActionOffset`.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), ActionFactor(1.5, schedule=InjectionSchedule(step=5)))
    """

    def __init__(self, factor: float | Sequence[float], *, action_key="action", clip: bool = True,
                 schedule: InjectionSchedule | None = None):
        super().__init__(action_key=action_key, clip=clip, schedule=schedule)
        self.factor = torch.as_tensor(factor, dtype=torch.float32)
        if not torch.isfinite(self.factor).all():
            raise ValueError(f"ActionFactor: factor must be finite, got {self.factor.tolist()}")

    def _perturb_action(self, action):
        return action * scaled_factor(self.factor.to(action), self.magnitude)

    def _parameters_to_check(self):
        return [("factor", self.factor)]

    def _describe(self):
        return f"factor={self.factor.tolist()}"


class ActionNoise(_ActionPerturbation):
    """Adds IID Gaussian noise (seeded) to the action sent to the env from the injection step on, then clips.

    Args:
        std: noise standard deviation (>= 0), scalar or per dimension. mean: noise mean (default 0).
        seed: seeds the noise generator (``None``: a fresh seed from the OS, see :func:`resolve_seed`).
        action_key, clip, schedule: as :class:`ActionOffset`.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), ActionNoise(0.2, seed=0))
    """

    def __init__(self, std: float | Sequence[float], *, mean: float = 0.0, seed: int | None = None,
                 action_key="action", clip: bool = True, schedule: InjectionSchedule | None = None):
        super().__init__(action_key=action_key, clip=clip, schedule=schedule)
        self.std = torch.as_tensor(std, dtype=torch.float32)
        if not (torch.isfinite(self.std) & (self.std >= 0)).all():
            raise ValueError(f"ActionNoise: std must be finite and >= 0, got {self.std.tolist()}")
        if not math.isfinite(mean):
            raise ValueError(f"ActionNoise: mean must be finite, got {mean}")
        self.mean = float(mean)
        self.generator = torch.Generator()
        self.generator.manual_seed(resolve_seed(seed))

    def _perturb_action(self, action):
        eps = torch.randn(action.shape, generator=self.generator, dtype=action.dtype).to(action.device)
        return action + self.magnitude * (self.mean + self.std.to(action) * eps)

    def _parameters_to_check(self):
        return [("std", self.std)]

    def _describe(self):
        return f"mean={self.mean}, std={self.std.tolist()}"


def action_perturbations(
    *,
    offset: float | Sequence[float] | None = None,
    factor: float | Sequence[float] | None = None,
    std: float | Sequence[float] | None = None,
    schedule: InjectionSchedule | None = None,
    seed: int | None = None,
) -> Compose:
    """The paper's combined action fault: ``clip((a + offset) * factor + noise)``, sharing one schedule.

    ``Compose`` inverts its transforms from the last to the first, so the offset is placed last; only the final
    result is clipped, as the simulator's control range does.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> t = action_perturbations(offset=0.2, factor=1.5, std=0.2, schedule=InjectionSchedule(step=3), seed=0)
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), t)
    """
    schedule = schedule if schedule is not None else InjectionSchedule.always()
    steps: list[_ActionPerturbation] = []
    if std is not None:
        steps.append(ActionNoise(std, seed=seed, schedule=schedule))
    if factor is not None:
        steps.append(ActionFactor(factor, schedule=schedule))
    if offset is not None:
        steps.append(ActionOffset(offset, schedule=schedule))
    if not steps:
        raise ValueError("action_perturbations needs at least one of offset, factor, std")
    for t in steps[1:]:
        t.clip = False  # applied first: only the final action (steps[0]) is clipped
    return Compose(*steps)
