"""Domain randomisation: perturbation parameters drawn afresh at every episode, for training robust policies.

:class:`DomainRandomisation` is a ``Compose`` of perturbation transforms (built at their neutral value, active
from the first step) and, for each, a :class:`RandomParameter` saying which attribute it draws and from which
range. Before every reset the perturbations restore the nominal physics (their own reset rule), then each
parameter is drawn for the new episode: with probability ``probability`` a magnitude ``m`` from its
:class:`MagnitudeRange`, else ``m = 0``; the attribute becomes ``neutral + m * (reference - neutral)``, the
convention of :class:`~torchrl_ood.transforms.InjectionSchedule` (``m = 1`` is the reference perturbation, e.g.
the suite's severe scenario). Draws are a pure function of ``(seed, episode index)``, so a seeded run replays.

The suite's ranges per task are in :func:`torchrl_ood.envs.randomisation`; one env at a time (physics
perturbations bind to one MuJoCo env: in a ``ParallelEnv`` build one per worker, each with its own seed).

Example:
    >>> import torch
    >>> from torchrl.envs import GymEnv, TransformedEnv
    >>> from torchrl_ood.transforms import ActionOffset
    >>> offset = RandomParameter(ActionOffset(0.0), "offset", torch.tensor(0.0), torch.tensor(0.2),
    ...                          MagnitudeRange(-1.5, 1.5, held_out=(0.85, 1.15)))
    >>> env = TransformedEnv(GymEnv("InvertedPendulum-v5"), DomainRandomisation(offset, probability=1.0, seed=0))
    >>> draws = []
    >>> for _ in range(3):
    ...     _ = env.rollout(2)
    ...     draws.append(round(env.transform.magnitudes["offset"], 3))
    >>> all(abs(m) < 0.85 or abs(m) > 1.15 for m in draws), len(set(draws))
    (True, 3)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from tensordict import TensorDictBase
from torchrl.envs.transforms import Compose, Transform

__all__ = ["MagnitudeRange", "RandomParameter", "DomainRandomisation"]


@dataclass(frozen=True)
class MagnitudeRange:
    """Magnitudes drawn uniformly from ``[low, high]`` without the band ``low_out < |m| < high_out`` (held out).

    The held-out band keeps the test magnitudes (``|m| = 1``: the severe scenario and its mirror image) out of
    training, so an evaluation at them measures robustness, not memorisation.

    Example:
        >>> r = MagnitudeRange(0.0, 1.5, held_out=(0.85, 1.15))
        >>> rng = np.random.default_rng(0)
        >>> draws = [r.sample(rng) for _ in range(1000)]
        >>> min(draws) >= 0.0 and max(draws) <= 1.5 and not any(0.85 < abs(m) < 1.15 for m in draws)
        True
    """

    low: float
    high: float
    held_out: tuple[float, float] | None = None

    def __post_init__(self):
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high):
            raise ValueError(f"MagnitudeRange needs finite low < high, got [{self.low}, {self.high}]")
        if self.held_out is not None:
            a, b = self.held_out
            if not 0 <= a < b:
                raise ValueError(f"held_out must be 0 <= a < b (a band of |m|), got {self.held_out}")
            if self._length() <= 0:
                raise ValueError(f"the held-out band {self.held_out} covers all of [{self.low}, {self.high}]")

    def _pieces(self) -> list[tuple[float, float]]:
        """The drawable sub-intervals of ``[low, high]``."""
        if self.held_out is None:
            return [(self.low, self.high)]
        a, b = self.held_out
        pieces = []
        for lo, hi in ((-math.inf, -b), (-a, a), (b, math.inf)):
            lo, hi = max(lo, self.low), min(hi, self.high)
            if lo < hi:
                pieces.append((lo, hi))
        return pieces

    def _length(self) -> float:
        return sum(hi - lo for lo, hi in self._pieces())

    def sample(self, rng: np.random.Generator) -> float:
        """One magnitude, uniform over the drawable part of the range."""
        pieces = self._pieces()
        u = rng.uniform(0.0, self._length())
        for lo, hi in pieces:
            if u <= hi - lo:
                return float(lo + u)
            u -= hi - lo
        return float(pieces[-1][1])

    def contains(self, m: float) -> bool:
        """Whether ``m`` can be drawn."""
        return any(lo <= m <= hi for lo, hi in self._pieces())


@dataclass
class RandomParameter:
    """One randomised attribute of a perturbation transform: ``neutral + m * (reference - neutral)`` per episode.

    Attributes:
        transform: the perturbation (built at its neutral value: factor 1, offset 0, std 0, zero force).
        attribute: the attribute drawn (``"factor"``, ``"offset"``, ``"std"``, ``"force"``).
        neutral: the attribute's value without perturbation (float, tensor or array: as the attribute).
        reference: its value at magnitude 1 (the suite's severe scenario).
        magnitudes: where ``m`` is drawn.
        name: the key in :attr:`DomainRandomisation.magnitudes` (default: the attribute).

    Example:
        >>> from torchrl_ood.transforms import BodyMassFactor
        >>> p = RandomParameter(BodyMassFactor(1.0), "factor", 1.0, 1.5, MagnitudeRange(-1.0, 1.5))
        >>> p.value(-1.0)
        0.5
    """

    transform: Transform
    attribute: str
    neutral: object
    reference: object
    magnitudes: MagnitudeRange
    name: str = ""

    def __post_init__(self):
        if not hasattr(self.transform, self.attribute):
            raise ValueError(f"{type(self.transform).__name__} has no attribute {self.attribute!r} to randomise")
        self.name = self.name or self.attribute

    def value(self, m: float):
        """The attribute's value at magnitude ``m``."""
        return self.neutral + m * (self.reference - self.neutral)

    def apply(self, m: float) -> None:
        setattr(self.transform, self.attribute, self.value(m))


class DomainRandomisation(Compose):
    """A ``Compose`` of perturbations whose parameters are redrawn before every reset (see the module doc).

    Args:
        parameters: the randomised parameters (their transforms form the ``Compose``, in this order).
        probability: chance that a parameter is perturbed in an episode (else it stays neutral), drawn
            independently per parameter and episode.
        seed: seeds the draws (episode ``k`` uses ``numpy.random.default_rng([seed, k])``).

    Attributes:
        magnitudes: ``name -> m`` of the current episode (0 where unperturbed).
        episodes: how many episodes have been drawn.

    Example:
        >>> import torch
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_ood.transforms import BodyMassFactor, mujoco_physics
        >>> mass = RandomParameter(BodyMassFactor(1.0), "factor", 1.0, 1.5, MagnitudeRange(-1.0, 1.5), "body_mass")
        >>> env = TransformedEnv(GymEnv("InvertedPendulum-v5"), DomainRandomisation(mass, probability=1.0, seed=1))
        >>> model, _ = mujoco_physics(env)
        >>> nominal = model.body_mass.sum()
        >>> _ = env.rollout(3)
        >>> m = env.transform.magnitudes["body_mass"]
        >>> bool(abs(model.body_mass.sum() / nominal - (1 + 0.5 * m)) < 1e-9)
        True
    """

    def __init__(self, *parameters: RandomParameter, probability: float = 0.5, seed: int = 0):
        if not parameters:
            raise ValueError("DomainRandomisation needs at least one RandomParameter")
        names = [p.name for p in parameters]
        if len(set(names)) != len(names):
            raise ValueError(f"randomised parameter names must be unique, got {names}")
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"probability must be in [0, 1], got {probability}")
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        super().__init__(*[p.transform for p in parameters])
        self.parameters = list(parameters)
        self.probability = float(probability)
        self.seed = int(seed)
        self.episodes = 0
        self.magnitudes = {p.name: 0.0 for p in self.parameters}

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        tensordict = super()._reset_env_preprocess(tensordict)  # the perturbations restore the nominal physics
        self.draw()
        return tensordict

    def draw(self) -> dict[str, float]:
        """Draw the next episode's magnitudes and set the parameters (called before every reset)."""
        rng = np.random.default_rng([self.seed, self.episodes])
        self.episodes += 1
        for p in self.parameters:
            on = rng.random() < self.probability
            m = p.magnitudes.sample(rng) if on else 0.0
            p.apply(m)
            self.magnitudes[p.name] = m
        return dict(self.magnitudes)

    def __repr__(self) -> str:
        inner = ", ".join(f"{p.name}~[{p.magnitudes.low}, {p.magnitudes.high}]" for p in self.parameters)
        return f"{type(self).__name__}({inner}, probability={self.probability}, seed={self.seed})"
