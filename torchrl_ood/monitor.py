"""``fit_monitor``: one call from nominal episodes to a detector that alarms at a calibrated false-alarm rate.

The recipe (measured in docs/results.md, "Alarms at a calibrated budget"):

1. a :class:`PEDM` ensemble is fitted on ``nominal_train`` (or ``base=`` reuses a fitted one);
2. the nominal calibration episodes are split by episode, inside the call, into a *standardisation* part and a
   *threshold* part, so that the statistics that standardise the residuals and the threshold never come from
   the same episodes (when they do, the threshold is optimistic and held-out false alarms leak above target);
3. a :class:`ResidualDetector` (a few statistics of the signed, empirically whitened residual) is standardised
   on the first part: its whitening, the spread of its EWMAs and the law of each statistic's episode maxima;
4. its threshold is the conformal order statistic of the per-episode maxima on the second part
   (``rule="episode_false_alarm"``): a new nominal episode like the calibration ones raises an alarm with
   probability at most ``false_alarm_rate``, on average over calibration sets. That needs at least
   ceil(1 / rate) - 1 threshold episodes (19 for 5 %), plus :data:`MIN_STANDARDISATION_EPISODES`; fewer raise a
   ``ValueError`` saying how many are needed. One calibration set's own rate is random (40 recalibrations on one
   task: 0 to 24 %); ``confidence=0.9`` picks a higher order statistic so that the rate holds for 90 % of
   calibration sets, which needs more threshold episodes (45 for 5 %, 50 calibration episodes in all).

Why these statistics (the per-step chi^2, the signed projections on the predicted motion and action effect and
the multivariate EWMA, all on the empirically whitened residual, one EWMA weight; each on the scale of its own
nominal episode maxima): see :mod:`torchrl_ood.detectors.residual` and docs/design.md, which give the
generalisation panel's design-half figures that chose them.

The returned detector goes straight into ``OODTransform`` or :func:`torchrl_ood.protect`. The false-alarm rate
is per *episode*: calibrate on episodes as long as, and from the same policy as, the ones you will monitor.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood import fit_monitor
    >>> def episodes(n, seed, gain=1.0):
    ...     g = torch.Generator().manual_seed(seed)
    ...     obs, act = torch.randn(n, 50, 2, generator=g), torch.randn(n, 50, 1, generator=g)
    ...     nxt = obs + gain * act + 0.05 * torch.randn(n, 50, 2, generator=g)
    ...     return TensorDict({"observation": obs, "action": act, "next": {"observation": nxt}}, [n, 50])
    >>> monitor = fit_monitor(episodes(8, 0), episodes(30, 1), false_alarm_rate=0.05, hidden=(32,),
    ...                       max_epochs=100)
    >>> monitor.calibration_["episodes"], monitor.calibration_["standardisation_episodes"]
    (19, 11)
    >>> bool(monitor.predict(episodes(4, 2, gain=0.5)).any(-1).all())  # a weaker actuator is flagged
    True
    >>> fit_monitor(episodes(8, 0), episodes(30, 1), false_alarm_rate=0.05, confidence=0.9)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ValueError: false_alarm_rate=0.05 with confidence=0.9 needs at least 50 nominal calibration episodes (45 ...
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase

from torchrl_ood.data import episode_ids, read_fit_transitions
from torchrl_ood.detectors import PEDM, ResidualDetector
from torchrl_ood.detectors.base import check_options, init_param_names
from torchrl_ood.detectors.episode_calibration import EPISODE_RULE, probability, required_episodes
from torchrl_ood.detectors.residual import SMOOTHING, STATISTICS
from torchrl_ood.envs import get_task

#: Nominal calibration episodes that standardise the residuals, beyond those that set the threshold.
MIN_STANDARDISATION_EPISODES = 5


def fit_monitor(nominal_train: TensorDictBase | None, nominal_calibration: TensorDictBase,
                false_alarm_rate: float = 0.05, *, confidence: float | None = None, base: PEDM | None = None,
                task: str | None = None, statistics: Sequence[str] = STATISTICS,
                smoothing: Sequence[float] = SMOOTHING, seed: int = 0, progress: bool = False,
                **pedm_options) -> ResidualDetector:
    """Fit the project's monitor on nominal episodes and calibrate it to ``false_alarm_rate`` per episode.

    Args:
        nominal_train: nominal episodes that train the PEDM ensemble (ignored when ``base`` is given).
        nominal_calibration: other nominal episodes (``[E, T]`` split at ``done`` or ``("collector",
            "traj_ids")``), split here into standardisation and threshold episodes.
        false_alarm_rate: the target probability that a nominal episode ever raises an alarm, in (0, 1) (any
            real number type: numpy and 0-dim torch values are stored as a Python float).
        confidence: ``None`` (default): the rate holds on average over calibration sets; a probability in
            (0, 1): the rate holds with that probability over calibration sets (needs more episodes, see
            :func:`~torchrl_ood.detectors.episode_calibration.required_episodes`).
        base: an already fitted :class:`PEDM` to reuse (it must not have been trained on the calibration episodes).
        task: a suite task name: its paper network sizes (``get_task(task).pedm_kwargs()``) for the PEDM.
        statistics, smoothing: the :class:`ResidualDetector`'s statistics and EWMA weights.
        seed: seeds the PEDM and the split of the calibration episodes.
        progress: show PEDM's training progress bar.
        **pedm_options: further :class:`PEDM` arguments (``hidden``, ``max_epochs``, ...).

    Returns:
        the fitted, calibrated :class:`ResidualDetector`; ``calibration_`` records the episodes of each part
        and the confidence.

    Raises:
        ValueError: before any training, for a rate or confidence outside (0, 1), too few calibration episodes
            for them (the message says how many), NaN/Inf in the episodes, dims that differ between train,
            calibration and ``base``, or invalid ``statistics`` / ``smoothing``.
        TypeError: before any training, for episodes that are not TensorDicts or a misspelt PEDM option.
        KeyError: before any training, for episodes that lack the observation, action or next-observation key.
    """
    false_alarm_rate = probability("false_alarm_rate", false_alarm_rate)
    confidence = None if confidence is None else probability("confidence", confidence)
    if base is not None and (not isinstance(base, PEDM) or not base.is_fitted):
        raise ValueError(f"base must be a fitted PEDM, got {type(base).__name__}"
                         f"{'' if not isinstance(base, PEDM) else ' (not fitted)'}")
    if base is None and nominal_train is None:
        raise ValueError("fit_monitor needs nominal_train episodes to fit the PEDM, or a fitted base=")
    options = {**(get_task(task).pedm_kwargs() if task else {}), "seed": seed, "progress": progress, **pedm_options}
    if base is None:  # a misspelt or invalid PEDM option fails here, before anything is trained
        check_options(PEDM, options, init_param_names(PEDM), init_param_names(PEDM))
    unfitted = base if base is not None else PEDM(**options)
    ResidualDetector(unfitted, statistics=statistics, smoothing=smoothing)  # refuses bad ones likewise
    _check_inputs(unfitted, None if base is not None else nominal_train, nominal_calibration)
    standardise, threshold = split_calibration(nominal_calibration, false_alarm_rate, seed, confidence=confidence)
    if base is None:
        base = unfitted.fit(nominal_train)
    detector = ResidualDetector(base, statistics=statistics, smoothing=smoothing).fit(standardise)
    detector.calibrate(threshold, rule=EPISODE_RULE, target=false_alarm_rate, confidence=confidence)
    detector.calibration_["standardisation_episodes"] = int(episode_ids(standardise).unique().numel())
    return detector


def _check_inputs(base: PEDM, train: TensorDictBase | None, calibration: TensorDictBase) -> None:
    """Refuse, before any training, episodes that miss a key, hold NaN/Inf, or whose dims differ (between the
    train and calibration episodes, or from a fitted ``base``): the errors fitting would raise minutes later."""
    dims = {} if not base.is_fitted else {"the base PEDM": (base.observation_dim_, base.action_dim_)}
    for name, td in (("nominal_train", train), ("nominal_calibration", calibration)):
        if td is None:
            continue
        if not isinstance(td, TensorDictBase):
            raise TypeError(f"{name} must be a TensorDict of nominal episodes, got {type(td).__name__}")
        data = read_fit_transitions(td, base.keys, name)
        dims[name] = (data.observation.shape[-1], data.action.shape[-1])
    if len(set(dims.values())) > 1:
        found = ", ".join(f"{name} {obs} / {act}" for name, (obs, act) in dims.items())
        raise ValueError(f"observation / action dims differ: {found}; train and calibrate on episodes of the same env")


def calibration_episodes_needed(false_alarm_rate: float, confidence: float | None = None) -> int:
    """The fewest nominal calibration episodes :func:`fit_monitor` accepts for a rate (and confidence): the
    threshold's :func:`~torchrl_ood.detectors.episode_calibration.required_episodes` plus
    :data:`MIN_STANDARDISATION_EPISODES`.

    Example:
        >>> calibration_episodes_needed(0.05), calibration_episodes_needed(0.05, confidence=0.9)
        (24, 50)
    """
    return required_episodes(false_alarm_rate, confidence) + MIN_STANDARDISATION_EPISODES


def split_calibration(nominal: TensorDictBase, false_alarm_rate: float, seed: int = 0, *,
                      confidence: float | None = None) -> tuple[TensorDictBase, TensorDictBase]:
    """Split nominal episodes into (standardisation, threshold) parts, whole episodes each, flat with
    ``("collector", "traj_ids")``: the threshold part gets max(required, half) of the episodes, where required
    is :func:`~torchrl_ood.detectors.episode_calibration.required_episodes` of the rate and confidence.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ood.monitor import split_calibration
        >>> td = TensorDict({"observation": torch.zeros(40, 10, 1)}, [40, 10])
        >>> [part["collector", "traj_ids"].unique().numel() for part in split_calibration(td, 0.05)]
        [20, 20]
        >>> td = TensorDict({"observation": torch.zeros(60, 10, 1)}, [60, 10])
        >>> [part["collector", "traj_ids"].unique().numel() for part in split_calibration(td, 0.05, confidence=0.9)]
        [15, 45]
    """
    if not isinstance(nominal, TensorDictBase):
        raise TypeError(f"nominal_calibration must be a TensorDict of nominal episodes, got {type(nominal).__name__}")
    flat = nominal.reshape(-1)
    ids = episode_ids(nominal).reshape(-1)
    flat.set(("collector", "traj_ids"), ids)
    episodes = ids.unique()
    n, needed = episodes.numel(), required_episodes(false_alarm_rate, confidence)
    if n < calibration_episodes_needed(false_alarm_rate, confidence):
        pair, rule, fix = ((f"false_alarm_rate={false_alarm_rate:g}", " = ceil(1/rate) - 1", "")
                           if confidence is None else
                           (f"false_alarm_rate={false_alarm_rate:g} with confidence={confidence:g}", "",
                            ", lower the confidence"))
        raise ValueError(f"{pair} needs at least {needed + MIN_STANDARDISATION_EPISODES} nominal calibration episodes "
                         f"({needed}{rule} to set the threshold, {MIN_STANDARDISATION_EPISODES} to standardise the "
                         f"residuals), got {n}; collect more nominal episodes{fix} or raise the rate")
    n_threshold = max(needed, math.ceil(n / 2))
    order = episodes[torch.randperm(n, generator=torch.Generator().manual_seed(seed))]
    threshold = torch.isin(ids, order[:n_threshold])
    return flat[~threshold], flat[threshold]
