"""Per-episode false-alarm calibration, shared by the detectors whose score is an episode statistic.

A sequential detector's score at step t summarises the episode so far; the natural budget is then the share of
*nominal episodes* that ever raise an alarm. ``calibrate(nominal, rule="episode_false_alarm", target=0.05)`` takes
the maximum of the score over each of n nominal episodes and sets the threshold to the ceil((n + 1)(1 - target))-th
smallest of the n maxima: for a new nominal episode exchangeable with the calibration episodes (same policy, same
horizon), the probability that its score ever exceeds the threshold is then at most ``target`` (the finite-sample,
"conformal" form of the (1 - target)-quantile). This needs n >= 1/target - 1 episodes (19 for 5 %).

That rate holds on average over calibration sets; one calibration set's own rate is random. With the k-th
smallest of n maxima as threshold (continuous scores), a new episode's alarm probability is Beta(n + 1 - k, k)
distributed over calibration sets: it exceeds ``target`` with probability P(Binomial(n, 1 - target) >= k).
``calibrate(..., confidence=0.9)`` takes the smallest k for which that is at most 1 - confidence
(:func:`confident_rank`), so the rate holds for 90 % of calibration sets; even k = n needs
n >= log(1 - confidence) / log(1 - target) episodes (45 for 5 % at 0.9), fewer raise a ``ValueError``.

Example:
    >>> from torchrl_ood.detectors.episode_calibration import conformal_rank, confident_rank, required_episodes
    >>> required_episodes(0.05), conformal_rank(20, 0.05), conformal_rank(40, 0.05)
    (19, 20, 39)
    >>> required_episodes(0.05, confidence=0.9), confident_rank(45, 0.05, 0.9), confident_rank(80, 0.05, 0.9)
    (45, 45, 79)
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


def required_episodes(target: float, confidence: float | None = None) -> int:
    """Fewest nominal episodes whose threshold guarantees a per-episode false-alarm rate ``target``: on average
    over calibration sets (``confidence=None``: ceil(1/target) - 1), or with probability ``confidence`` (the
    largest maximum as threshold exceeds the target with probability (1 - target)^n <= 1 - confidence)."""
    if confidence is None:
        return math.ceil(1.0 / target - 1.0 - 1e-9)
    return math.ceil(math.log1p(-confidence) / math.log1p(-target) - 1e-9)


def conformal_rank(n: int, target: float) -> int:
    """The 1-based rank, among n sorted episode maxima, of the conformal threshold: ceil((n + 1)(1 - target))."""
    return math.ceil((n + 1) * (1.0 - target) - 1e-9)


def confident_rank(n: int, target: float, confidence: float) -> int:
    """The smallest 1-based rank k, among n sorted episode maxima, whose threshold keeps the per-episode
    false-alarm rate at most ``target`` with probability ``confidence`` over calibration sets: the rate is
    Beta(n + 1 - k, k), so k is the smallest with P(Binomial(n, 1 - target) >= k) <= 1 - confidence.

    Raises ``ValueError`` naming :func:`required_episodes` when even k = n cannot.

    Example:
        >>> from torchrl_ood.detectors.episode_calibration import confident_rank
        >>> confident_rank(100, 0.05, 0.9), confident_rank(100, 0.05, 0.5)
        (99, 96)
    """
    needed = required_episodes(target, confidence)
    if n < needed:
        raise ValueError(f"{n} nominal episodes cannot hold a false-alarm rate of {target:g} per episode with "
                         f"confidence {confidence:g}: that needs at least {needed} episodes ((1 - target)^n <= "
                         "1 - confidence); collect more nominal episodes, lower the confidence or raise the target")
    rank, tail = n, _binomial_pmf(n, n, 1.0 - target)  # tail = P(Binomial(n, 1 - target) >= rank)
    while rank > 1 and tail + _binomial_pmf(n, rank - 1, 1.0 - target) <= 1.0 - confidence + 1e-12:  # float sums
        rank -= 1
        tail += _binomial_pmf(n, rank, 1.0 - target)
    return rank


def _binomial_pmf(n: int, j: int, p: float) -> float:
    """P(Binomial(n, p) = j), through logarithms so that large n does not overflow."""
    log_choose = math.lgamma(n + 1) - math.lgamma(j + 1) - math.lgamma(n - j + 1)
    return math.exp(log_choose + j * math.log(p) + (n - j) * math.log1p(-p))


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
                  k: float = 1.5, q: float = 0.99, confidence: float | None = None):
        """Set ``threshold_`` from nominal episodes ``validation``.

        ``rule="episode_false_alarm"`` (default): at most a ``target`` share of nominal episodes ever exceed the
        threshold (see the module docstring), on average over calibration sets (``confidence=None``) or with
        probability ``confidence`` (:func:`confident_rank`; too few episodes raise a ``ValueError`` naming how
        many it needs); ``calibration_`` records the episodes used, the confidence and the rate they give.
        Without a confidence and with fewer than :func:`required_episodes` episodes the threshold is the
        largest maximum and a warning says the target is not guaranteed. Other rules (``"max"``,
        ``"quantile"``, ...) act on the per-step values of the score as for any detector.
        """
        if rule != EPISODE_RULE:
            if confidence is not None:
                raise ValueError(f"confidence applies to rule={EPISODE_RULE!r} only, not rule={rule!r}")
            return super().calibrate(validation, rule, k=k, q=q)
        target = probability("target", target)
        confidence = None if confidence is None else probability("confidence", confidence)
        maxima = self.episode_maxima(validation).double()
        n = maxima.numel()
        if n == 0:
            raise ValueError("cannot calibrate on zero nominal episodes")
        if not torch.isfinite(maxima).all():
            raise ValueError(f"{int((~torch.isfinite(maxima)).sum())} of {n} nominal episodes reach a NaN/Inf "
                             "statistic: the calibration data holds non-finite values or is not nominal")
        rank = conformal_rank(n, target) if confidence is None else confident_rank(n, target, confidence)
        if rank > n:
            warnings.warn(f"{n} nominal episodes cannot guarantee a false-alarm rate of {target:g} per episode "
                          f"(needs at least {required_episodes(target)}); using the largest episode maximum")
        self.threshold_ = float(torch.sort(maxima).values[min(rank, n) - 1])
        self.calibration_ = {"rule": rule, "target": target, "confidence": confidence, "episodes": n,
                             "false_alarm_rate": float((maxima > self.threshold_).double().mean())}
        return self

    def false_alarm_rate(self, nominal: TensorDictBase) -> float:
        """Share of the nominal episodes in ``nominal`` whose score ever exceeds ``threshold_``."""
        if self.threshold_ is None:
            raise NotFittedError("no threshold: call calibrate(nominal, rule='episode_false_alarm') first")
        return float((self.episode_maxima(nominal) > self.threshold_).double().mean())
