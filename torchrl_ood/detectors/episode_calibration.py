"""Per-episode false-alarm calibration, shared by the detectors whose score is an episode statistic.

A sequential detector's score at step t summarises the episode so far; the natural budget is then the share of
*nominal episodes* that ever raise an alarm. ``calibrate(nominal, rule="episode_false_alarm", target=0.05)`` takes
the maximum of the score over each of n nominal episodes and sets the threshold to the ceil((n + 1)(1 - target))-th
smallest of the n maxima: for a new nominal episode exchangeable with the calibration episodes (same policy, same
horizon), the probability that its score ever exceeds the threshold is then at most ``target`` (the finite-sample,
"conformal" form of the (1 - target)-quantile). This needs n >= 1/target - 1 episodes (19 for 5 %).

Example:
    >>> from torchrl_ood.detectors.episode_calibration import conformal_rank, required_episodes
    >>> required_episodes(0.05), conformal_rank(20, 0.05), conformal_rank(40, 0.05)
    (19, 20, 39)
"""
from __future__ import annotations

import math
import warnings

import torch
from tensordict import TensorDictBase

from torchrl_ood.data import episode_ids
from torchrl_ood.detectors.base import NotFittedError

EPISODE_RULE = "episode_false_alarm"


def probability(name: str, value) -> float:
    """``value`` (a Python, numpy or 0-dim torch number) as a Python float in (0, 1); ``ValueError`` otherwise.

    Example:
        >>> import numpy as np
        >>> from torchrl_ood.detectors.episode_calibration import probability
        >>> probability("false_alarm_rate", np.float32(0.25))
        0.25
    """
    try:
        if isinstance(value, (bool, str, bytes)) or getattr(value, "ndim", 0) != 0:
            raise TypeError
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in (0, 1), got {value!r} ({type(value).__name__})") from None
    if not 0.0 < number < 1.0:
        raise ValueError(f"{name} must be a probability in (0, 1), got {value!r}")
    return number


def required_episodes(target: float) -> int:
    """Fewest nominal episodes whose conformal threshold guarantees a per-episode false-alarm rate ``target``."""
    return math.ceil(1.0 / target - 1.0 - 1e-9)


def conformal_rank(n: int, target: float) -> int:
    """The 1-based rank, among n sorted episode maxima, of the conformal threshold: ceil((n + 1)(1 - target))."""
    return math.ceil((n + 1) * (1.0 - target) - 1e-9)


class EpisodeCalibration:
    """Mixin for :class:`~torchrl_ood.detectors.base.OODDetector` subclasses: per-episode maxima, the conformal
    ``"episode_false_alarm"`` threshold and the achieved false-alarm rate on held-out nominal episodes.

    Example:
        >>> from torchrl_ood import SequentialDetector
        >>> from torchrl_ood.detectors.episode_calibration import EpisodeCalibration
        >>> issubclass(SequentialDetector, EpisodeCalibration)
        True
    """

    def episode_maxima(self, transitions: TensorDictBase) -> torch.Tensor:
        """The maximum of the score over each episode of ``transitions`` ([n_episodes], in episode-id order)."""
        scores = self.score(transitions).flatten()
        _, episode = torch.unique(episode_ids(transitions).flatten(), return_inverse=True)
        maxima = torch.full((int(episode.max()) + 1 if episode.numel() else 0,), -math.inf)
        return maxima.scatter_reduce(0, episode, scores, reduce="amax")

    def calibrate(self, validation: TensorDictBase, rule: str = EPISODE_RULE, target: float = 0.05,
                  k: float = 1.5, q: float = 0.99):
        """Set ``threshold_`` from nominal episodes ``validation``.

        ``rule="episode_false_alarm"`` (default): at most a ``target`` share of nominal episodes ever exceed the
        threshold (see the module docstring); ``calibration_`` records the episodes used and the rate they
        give. With fewer than :func:`required_episodes` episodes the threshold is the largest maximum and a
        warning says the target is not guaranteed. Other rules (``"max"``, ``"quantile"``, ...) act on the
        per-step values of the score as for any detector.
        """
        if rule != EPISODE_RULE:
            return super().calibrate(validation, rule, k=k, q=q)
        target = probability("target", target)
        maxima = self.episode_maxima(validation).double()
        n = maxima.numel()
        if n == 0:
            raise ValueError("cannot calibrate on zero nominal episodes")
        if not torch.isfinite(maxima).all():
            raise ValueError(f"{int((~torch.isfinite(maxima)).sum())} of {n} nominal episodes reach a NaN/Inf "
                             "statistic: the calibration data holds non-finite values or is not nominal")
        rank = conformal_rank(n, target)
        if rank > n:
            warnings.warn(f"{n} nominal episodes cannot guarantee a false-alarm rate of {target:g} per episode "
                          f"(needs at least {required_episodes(target)}); using the largest episode maximum")
        self.threshold_ = float(torch.sort(maxima).values[min(rank, n) - 1])
        self.calibration_ = {"rule": rule, "target": target, "episodes": n,
                             "false_alarm_rate": float((maxima > self.threshold_).double().mean())}
        return self

    def false_alarm_rate(self, nominal: TensorDictBase) -> float:
        """Share of the nominal episodes in ``nominal`` whose score ever exceeds ``threshold_``."""
        if self.threshold_ is None:
            raise NotFittedError("no threshold: call calibrate(nominal, rule='episode_false_alarm') first")
        return float((self.episode_maxima(nominal) > self.threshold_).double().mean())
