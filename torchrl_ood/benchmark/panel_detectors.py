"""The detectors the panel measures, all calibrated per episode at the same false-alarm budget.

A registry ``name -> factory(inputs)``: ``inputs`` (:class:`DetectorInputs`) holds the (env, policy)'s fitted
PEDM, its nominal training episodes, the calibration episodes and their standardisation / threshold halves
(:func:`torchrl_ood.monitor.split_calibration`), the rate and the seed; the factory returns a calibrated detector
(``score``, ``episode_maxima``, ``threshold_``). Add a variant with :func:`register_panel_detector` and run only it
with ``torchrl-ood panel --detectors NAME``: it reuses the stored episodes and PEDMs.

- ``monitor``: :func:`~torchrl_ood.monitor.fit_monitor` on the calibration episodes with the PEDM as base;
  ``monitor (1464233)`` is the previous ``fit_monitor`` (before the alarm redesign), whose stored results a run
  keeps: it cannot be measured again; ``monitor v4 (no MEWMA)`` the v4 candidate, without the MEWMA statistic, measured only when named.
- ``PEDM per-step`` and ``PEDM + CUSUM``: a 1-step window, and CUSUM with per-step standardisation, over PEDM's
  log-scores.
- ``KNN+``: the paper's KNN+ (1-NN distance of the z-scored transition (s, a, s') to the training transitions),
  calibrated per episode as PEDM per-step (``SequentialDetector(statistic="window", window=1)``).

Example:
    >>> from torchrl_ood.benchmark.panel_detectors import detector_names, get_panel_detector
    >>> detector_names()
    ['monitor', 'PEDM per-step', 'PEDM + CUSUM', 'KNN+']
    >>> detector_names(stored=True)[:3]
    ['monitor', 'monitor v4 (no MEWMA)', 'monitor (1464233)']
    >>> get_panel_detector("nope")
    Traceback (most recent call last):
    ...
    ValueError: unknown panel detector 'nope'; registered: monitor, monitor v4 (no MEWMA), monitor (1464233), PEDM per-step, PEDM + CUSUM, KNN+
"""
from __future__ import annotations

import re
from typing import Callable, NamedTuple

from tensordict import TensorDictBase

from torchrl_ood.detectors.classical import KNNDetector
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.detectors.residual import STATISTICS
from torchrl_ood.detectors.sequential import SequentialDetector
from torchrl_ood.monitor import fit_monitor


class DetectorInputs(NamedTuple):
    """What a calibrated detector's factory gets for one (env, policy): ``base`` is the fitted model it is built on
    (the task's PEDM; DEXTER for the benchmark's DEXTER+C)."""

    base: OODDetector
    train: TensorDictBase
    calibration: TensorDictBase
    standardise: TensorDictBase
    threshold: TensorDictBase
    rate: float
    seed: int


Factory = Callable[[DetectorInputs], object]
_REGISTRY: dict[str, Factory] = {}
_OPT_IN: set[str] = set()  # measured only when named (--detectors); their stored results are exported


def register_panel_detector(name: str, factory: Factory, default: bool = True) -> str:
    """Add (or replace) the panel detector ``name``; ``default=False``: a run measures it only when asked by name.
    Returns the name."""
    _REGISTRY[name] = factory
    (_OPT_IN.discard if default else _OPT_IN.add)(name)
    return name


def get_panel_detector(name: str) -> Factory:
    """The factory of panel detector ``name``; an unknown name raises ``ValueError`` listing the registered ones."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown panel detector {name!r}; registered: {', '.join(_REGISTRY)}")
    return _REGISTRY[name]


def detector_names(stored: bool = False) -> list[str]:
    """Names of the registered panel detectors that a run measures by default, in registration order; with
    ``stored``, also the opt-in ones whose stored results a run keeps (a candidate, or :data:`PREVIOUS_MONITOR`,
    which cannot be measured again)."""
    return [name for name in _REGISTRY if stored or name not in _OPT_IN]


def slug(name: str) -> str:
    """A file-name form of a detector name (``"PEDM + CUSUM"`` -> ``"pedm-plus-cusum"``)."""
    return re.sub(r"[^a-z0-9]+", "-", name.lower().replace("+", " plus ")).strip("-")


def _per_step(base, inputs: DetectorInputs, **options) -> SequentialDetector:
    return SequentialDetector(base, **options).fit(inputs.standardise).calibrate(inputs.threshold, target=inputs.rate)


register_panel_detector("monitor", lambda i: fit_monitor(None, i.calibration, i.rate, base=i.base, seed=i.seed))
#: The v4 candidate (docs/design.md): fit_monitor's statistics less the MEWMA.
MONITOR_V4 = register_panel_detector("monitor v4 (no MEWMA)", lambda i: fit_monitor(
    None, i.calibration, i.rate, base=i.base, seed=i.seed, statistics=[s for s in STATISTICS if s != "mewma"]),
    default=False)


def _stored_only(name: str, version: str) -> Factory:
    def factory(inputs: DetectorInputs):
        raise ValueError(f"panel detector {name!r} was measured by {version}; this version keeps its stored "
                         "results but cannot measure it again")
    return factory


#: fit_monitor before the alarm redesign (main at 1464233: the max over dozens of EWMA statistics, each scaled by
#: the median of its nominal episode maxima), kept as the baseline its stored results give.
PREVIOUS_MONITOR = register_panel_detector("monitor (1464233)", _stored_only("monitor (1464233)", "main at 1464233"),
                                           default=False)
register_panel_detector("PEDM per-step", lambda i: _per_step(i.base, i, statistic="window", window=1))
register_panel_detector("PEDM + CUSUM", lambda i: _per_step(i.base, i, statistic="cusum", standardise="step"))
register_panel_detector("KNN+", lambda i: _per_step(KNNDetector(features="transition").fit(i.train), i,
                                                    statistic="window", window=1))
