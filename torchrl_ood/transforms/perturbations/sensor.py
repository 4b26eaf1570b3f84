"""Sensor perturbations: :class:`SensorNoise`, :class:`SensorShutdown`, :class:`SensorCalibration`,
:class:`SensorDrift`. They corrupt chosen observation dimensions of the step output from the onset on.

Example:
    >>> from torchrl.envs import GymEnv, TransformedEnv
    >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), SensorShutdown(dims=[0], schedule=InjectionSchedule(step=1)))
    >>> (env.rollout(3)["next", "observation"][1:, 0] == 0).tolist()
    [True, True]
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torchrl.data import Composite

from torchrl_ood.transforms.perturbations.base import ScheduledPerturbation
from torchrl_ood.transforms.perturbations.schedule import InjectionSchedule, resolve_seed, scaled_factor

__all__ = ["SensorNoise", "SensorShutdown", "SensorCalibration", "SensorDrift"]


class _SensorPerturbation(ScheduledPerturbation):
    """Corrupts chosen observation dimensions of the step output from the injection step on.

    ``dims``: explicit indices (validated against the observation spec), or ``None`` for a random subset of
    ``fraction`` of the dimensions (at least one), redrawn at each reset of each sub-env.
    """

    def __init__(self, *, dims: Sequence[int] | None = None, fraction: float = 1 / 3, observation_key="observation",
                 seed: int | None = None, schedule: InjectionSchedule | None = None):
        super().__init__(schedule=schedule, in_keys=[observation_key], out_keys=[observation_key])
        if dims is not None:
            dims = [int(d) for d in ([dims] if isinstance(dims, int) else dims)]
            if not dims:
                raise ValueError("dims must name at least one observation dimension (or be None)")
        if not 0 < fraction <= 1:
            raise ValueError(f"fraction must be in (0, 1], got {fraction}")
        self.dims = dims
        self.fraction = float(fraction)
        self.observation_key = observation_key
        self.generator = torch.Generator()
        self.generator.manual_seed(resolve_seed(seed))

    def _init_state(self) -> None:
        super()._init_state()
        self._mask: torch.Tensor | None = None  # [*batch, D] dims affected in the current episode

    def _check_dims(self, size: int) -> None:
        if self.dims is not None:
            bad = [d for d in self.dims if not -size <= d < size]
            if bad:
                raise ValueError(
                    f"{type(self).__name__}: dims {bad} out of range for {self.observation_key!r} of size {size}"
                )

    def set_container(self, container) -> None:
        super().set_container(container)
        parent = self.parent
        if parent is not None and self.observation_key in parent.observation_spec.keys(True):
            self._check_dims(parent.observation_spec[self.observation_key].shape[-1])

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.observation_key not in observation_spec.keys(True):
            raise KeyError(f"{type(self).__name__}: {self.observation_key!r} is not an observation of this env")
        self._check_dims(observation_spec[self.observation_key].shape[-1])
        return super().transform_observation_spec(observation_spec)

    def _draw_mask(self, reset: torch.Tensor, size: int) -> None:
        """Redraw the affected dimensions of the sub-envs in ``reset``."""
        if self._mask is None or self._mask.shape != (*reset.shape, size):
            self._mask = torch.zeros(*reset.shape, size, dtype=torch.bool)
            reset = torch.ones(reset.shape, dtype=torch.bool)
        n = int(reset.sum())
        fresh = torch.zeros(n, size, dtype=torch.bool)
        if self.dims is not None:
            fresh[:, self.dims] = True
        else:
            k = max(1, round(self.fraction * size))
            fresh.scatter_(1, torch.rand(n, size, generator=self.generator).argsort(-1)[:, :k], True)
        self._mask = self._mask.clone()
        self._mask[reset] = fresh

    def _on_reset(self, mask, tensordict_reset):
        self._draw_mask(mask, tensordict_reset.get(self.observation_key).shape[-1])

    def _perturb_next(self, next_tensordict, active):
        obs = next_tensordict.get(self.observation_key)
        if self._mask is None or self._mask.shape != obs.shape:  # step data without a reset (no env)
            self._draw_mask(torch.ones(active.shape, dtype=torch.bool), obs.shape[-1])
        where = (self._mask & active.unsqueeze(-1)).to(obs.device)
        if where.any():
            next_tensordict.set(self.observation_key, torch.where(where, self._corrupt(obs, active), obs))
        return next_tensordict

    @property
    def affected_dims(self) -> torch.Tensor | None:
        """Bool mask ``[*batch, D]`` of the dimensions corrupted in the current episode (``None`` before a step)."""
        return self._mask

    def _corrupt(self, obs: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _describe(self):
        return f"dims={self.dims if self.dims is not None else f'random {self.fraction:.3g}'}"


class SensorNoise(_SensorPerturbation):
    """Adds IID Gaussian noise ``N(mean, std²)`` (seeded) to the chosen observation dimensions once injected.

    Args:
        mean: noise mean. std: noise standard deviation (>= 0).
        dims: indices, or ``None`` for a random third redrawn at each reset (``fraction``).
        seed: seeds the noise and the drawn dims. observation_key, schedule: as usual.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), SensorNoise(0.0, 0.12, seed=0))
        >>> _ = env.rollout(2)
        >>> env.transform.affected_dims.sum().item()  # a third of 17 dims
        6
    """

    def __init__(self, mean: float = 0.0, std: float = 1.0, **kwargs):
        super().__init__(**kwargs)
        if not (math.isfinite(std) and std >= 0):
            raise ValueError(f"SensorNoise: std must be >= 0, got {std}")
        if not math.isfinite(mean):
            raise ValueError(f"SensorNoise: mean must be finite, got {mean}")
        self.mean, self.std = float(mean), float(std)

    def _corrupt(self, obs, active):
        eps = torch.randn(obs.shape, generator=self.generator, dtype=obs.dtype).to(obs.device)
        return obs + self.magnitude * (self.mean + self.std * eps)

    def _describe(self):
        return f"mean={self.mean}, std={self.std}, {super()._describe()}"


class SensorShutdown(_SensorPerturbation):
    """Zeroes the chosen observation dimensions once injected (a dead sensor).

    With a schedule magnitude ``m`` the reading is ``(1 - m) x``.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), SensorShutdown(dims=[0, 1]))
        >>> env.rollout(3)["next", "observation"][:, :2].abs().sum().item()
        0.0
    """

    def _corrupt(self, obs, active):
        return obs * (1.0 - self.magnitude)


class SensorCalibration(_SensorPerturbation):
    """Multiplies the chosen observation dimensions by a calibration factor once injected.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), SensorCalibration(1.25, seed=0))
        >>> env.rollout(3)["next", "ood_label"].all().item()
        True
    """

    def __init__(self, factor: float, **kwargs):
        super().__init__(**kwargs)
        if not math.isfinite(factor):
            raise ValueError(f"SensorCalibration: factor must be finite, got {factor}")
        self.factor = float(factor)

    def _corrupt(self, obs, active):
        return obs * scaled_factor(self.factor, self.magnitude)

    def _describe(self):
        return f"factor={self.factor}, {super()._describe()}"


class SensorDrift(_SensorPerturbation):
    """Adds a drift ``t / c`` to the chosen observation dimensions, ``t`` counting perturbed steps from 1.

    Args:
        c: the drift time constant (> 0): after ``c`` perturbed steps the offset reaches 1.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), SensorDrift(50000, seed=0))
        >>> env.rollout(3)["next", "ood_label"].all().item()
        True
    """

    def __init__(self, c: float, **kwargs):
        super().__init__(**kwargs)
        if not (math.isfinite(c) and c > 0):
            raise ValueError(f"SensorDrift: c must be > 0, got {c}")
        self.c = float(c)

    def _corrupt(self, obs, active):
        t = (self._clock - self._onset + 1).clamp_min(0).to(obs)
        return obs + self.magnitude * (t / self.c).unsqueeze(-1)

    def _describe(self):
        return f"c={self.c}, {super()._describe()}"
