"""When a perturbation switches on and how strongly: :class:`InjectionSchedule`, and the seeds it draws from.

Example:
    >>> InjectionSchedule(step=10)
    InjectionSchedule(step=10, magnitude=1.0, seed=...)
"""
from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["InjectionSchedule"]


def resolve_seed(seed: int | None) -> int:
    """``seed`` as an int, or for ``None`` a fresh one from the operating system's entropy.

    Never from torch's global generator: an unseeded perturbation must not shift the user's random stream.

    Example:
        >>> _ = torch.manual_seed(0); expected = torch.rand(1)
        >>> _ = torch.manual_seed(0); _ = resolve_seed(None); bool(torch.rand(1) == expected)
        True
    """
    return int(np.random.SeedSequence().entropy % 2**62) if seed is None else int(seed)


class InjectionSchedule:
    """When a perturbation switches on: a fixed step, or a step drawn uniformly per episode and per sub-env.

    The onset is the index of the first perturbed transition (0 = from the first step after reset). Draws are a
    pure function of ``(seed, sub-env index, episode index)``, so every transform that shares one schedule (or an
    equal one) switches on at the same step, and a seeded run replays exactly.

    Args:
        step: fixed onset for every episode. Give either ``step`` or ``horizon``.
        low: smallest drawn onset (the paper draws in ``[2, episode length)``).
        horizon: drawn onsets are ``< horizon``.
        magnitude: strength of the perturbation, for sweeps: ``0`` is nominal, ``1`` the perturbation as given;
            each transform interpolates its parameter linearly (factor ``1 + m (f - 1)``, offset ``m o``, ...).
        seed: seeds the draws; ``None`` takes a fresh seed from the OS (never from torch's global generator).

    Example:
        >>> sched = InjectionSchedule(low=2, horizon=1000, seed=0)
        >>> sched.onsets(torch.tensor([0, 1]), torch.tensor([0, 0])).tolist()  # two sub-envs, first episode
        [850, 523]
        >>> InjectionSchedule(step=10).onsets(torch.tensor([0]), torch.tensor([3])).tolist()
        [10]
    """

    def __init__(
        self,
        step: int | None = None,
        *,
        low: int = 2,
        horizon: int | None = None,
        magnitude: float = 1.0,
        seed: int | None = None,
    ):
        if (step is None) == (horizon is None):
            raise ValueError("InjectionSchedule needs either a fixed `step` or a `horizon` to draw [low, horizon) from")
        if step is not None and step < 0:
            raise ValueError(f"injection step must be >= 0, got {step}")
        if horizon is not None and not 0 <= low < horizon:
            raise ValueError(f"need 0 <= low < horizon, got low={low}, horizon={horizon}")
        self.step = step
        self.low = low
        self.horizon = horizon
        self.magnitude = checked_magnitude(magnitude)
        if seed is not None and seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.seed = resolve_seed(seed)

    def onsets(self, index: torch.Tensor, episode: torch.Tensor) -> torch.Tensor:
        """Onset steps (int64) for the sub-envs ``index`` in their episodes ``episode`` (1-D tensors, same length)."""
        if self.step is not None:
            return torch.full(index.shape, self.step, dtype=torch.int64)
        draws = [np.random.default_rng([self.seed, i, e]).integers(self.low, self.horizon)
                 for i, e in zip(index.tolist(), episode.tolist())]
        return torch.tensor(draws, dtype=torch.int64).reshape(index.shape)

    def __repr__(self) -> str:
        when = f"step={self.step}" if self.step is not None else f"low={self.low}, horizon={self.horizon}"
        return f"InjectionSchedule({when}, magnitude={self.magnitude}, seed={self.seed})"

    @classmethod
    def always(cls) -> InjectionSchedule:
        """Active from the first transition of every episode (the default of every perturbation)."""
        return cls(step=0)


def checked_magnitude(magnitude: float) -> float:
    """``magnitude`` as a float, or ``ValueError`` unless it is finite and >= 0 (a schedule's magnitude).

    Example:
        >>> checked_magnitude(1)
        1.0
    """
    if not math.isfinite(magnitude) or magnitude < 0:
        raise ValueError(f"magnitude must be a finite number >= 0, got {magnitude}")
    return float(magnitude)


def scaled_factor(factor: float, magnitude: float) -> float:
    """A factor interpolated by a schedule's magnitude: ``1`` at magnitude 0, ``factor`` at magnitude 1.

    Example:
        >>> scaled_factor(1.5, 0.5)
        1.25
    """
    return 1.0 + magnitude * (factor - 1.0)
