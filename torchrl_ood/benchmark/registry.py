"""The benchmark's detector registry: a name, how to build the detector for a task, and which fit it shares.

Variants that differ only in how a fitted model turns predictions into a score (PEDM's ``scoring`` and
``aggregation``) share one fit: entries with the same ``fit_key`` are fitted once per task and scored with their
own ``score_params`` set on a copy. Any detector with the :class:`~torchrl_ood.detectors.base.OODDetector`
contract joins with :func:`register_detector`; the baselines' ``BASELINES`` dict is picked up when present.

Beside the paper's detectors, the peers: ``DEXTER`` (catch22 features: tsfresh's, the original's, cost about 150x
more per window, see docs/dexter.md; ``params={"DEXTER": {"features": "tsfresh"}}`` asks for them) and
``EpisodeMeanRBF``, scored with the paper's metrics like the baselines.

The calibrated alarms (``calibrated`` entries, :data:`ALARMS`) are built from a fitted model and the run's
``"nominal-cal"`` episodes: ``monitor``, ``PEDM per-step`` and ``PEDM + CUSUM`` share PEDM's fit and are built
exactly as the generalisation panel builds them (:mod:`torchrl_ood.benchmark.panel_detectors`); ``DEXTER+C``
shares DEXTER's fit, standardises its CUSUM on the calibration episodes' first half and sets its threshold on the
second. Their cells hold the alarm measurement at the run's per-episode budget instead of the paper's metrics (see
:mod:`torchrl_ood.benchmark.jobs`).

Example:
    >>> from torchrl_ood.benchmark.registry import get_detector_spec
    >>> spec = get_detector_spec("PEDM-pdf")
    >>> spec.fit_key, spec.score_params
    ('PEDM', {'scoring': 'pdf'})
"""
from __future__ import annotations

import copy
from functools import partial
from dataclasses import dataclass, field
from typing import Callable

from torchrl_ood.benchmark.config import BenchmarkConfig
from torchrl_ood.benchmark.panel_detectors import DetectorInputs, get_panel_detector
from torchrl_ood.detectors import BASELINES
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.detectors.dexter import DEXTER, DEXTERCusum
from torchrl_ood.detectors.episode_mean_rbf import EpisodeMeanRBF
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.envs import get_task

#: factory(task name, config) -> an unfitted detector (seeded from ``config.seed``)
Factory = Callable[[str, BenchmarkConfig], OODDetector]


@dataclass(frozen=True)
class DetectorSpec:
    """A registered detector.

    Attributes:
        name: the name used on the command line and in the tables.
        factory: ``factory(task, config)`` builds the unfitted detector, seeded from ``config.seed`` and with the
            config's overrides (``config.pedm`` for PEDM, ``config.params[name]`` for any entry).
        fit_key: entries with the same key share one fitted model per task.
        score_params: attributes set on a copy of the fitted model before scoring.
        calibrated: for a calibrated alarm, ``calibrated(inputs)`` turns the fitted model and the calibration
            episodes (:class:`~torchrl_ood.benchmark.panel_detectors.DetectorInputs`) into the detector scored.

    Example:
        >>> DetectorSpec("MINE", lambda task, config: PEDM(seed=config.seed)).fit_key
        'MINE'
    """

    name: str
    factory: Factory
    fit_key: str = ""
    score_params: dict = field(default_factory=dict)
    calibrated: Callable[[DetectorInputs], OODDetector] | None = None

    def __post_init__(self):
        if not self.fit_key:
            object.__setattr__(self, "fit_key", self.name)

    def scorer(self, fitted: OODDetector) -> OODDetector:
        """The detector that scores for this entry: ``fitted`` itself, or a copy with ``score_params`` set."""
        if not self.score_params:
            return fitted
        unknown = set(self.score_params) - set(fitted.get_params())
        if unknown:
            raise ValueError(f"{self.name}: {type(fitted).__name__} has no parameters {sorted(unknown)}")
        scorer = copy.deepcopy(fitted)
        for name, value in self.score_params.items():
            setattr(scorer, name, value)
        return scorer


_REGISTRY: dict[str, DetectorSpec] = {}


def register_detector(name: str, factory: Factory, fit_key: str | None = None,
                      score_params: dict | None = None) -> DetectorSpec:
    """Add (or replace) a registry entry and return it.

    Example:
        >>> from torchrl_ood.detectors.classical import KNNDetector
        >>> register_detector("KNN-transition", lambda task, config: KNNDetector(features="transition")).name
        'KNN-transition'
    """
    spec = DetectorSpec(name, factory, fit_key or name, dict(score_params or {}))
    _REGISTRY[name] = spec
    return spec


def _pedm_factory(name: str, **variant) -> Factory:
    def build(task: str, config: BenchmarkConfig) -> PEDM:
        return PEDM(**{**get_task(task).pedm_kwargs(), "seed": config.seed, "progress": False, **config.pedm,
                       **config.params.get(name, {}), **variant})

    return build


def _register_pedm() -> None:
    register_detector("PEDM", _pedm_factory("PEDM"))
    for scoring, name in (("pdf", "PEDM-pdf"), ("cdf", "PEDM-cdf"), ("variance", "PEDM-var")):
        register_detector(name, _pedm_factory("PEDM"), fit_key="PEDM", score_params={"scoring": scoring})
    for aggregation in ("mean", "median", "max"):
        register_detector(f"PEDM-{aggregation}", _pedm_factory("PEDM"), fit_key="PEDM",
                          score_params={"aggregation": aggregation})
    # Fig. 2's dynamics-model ablation: single deterministic / single probabilistic / deterministic ensemble.
    register_detector("PEDM-1det", _pedm_factory("PEDM-1det", members=1, probabilistic=False))
    register_detector("PEDM-1prob", _pedm_factory("PEDM-1prob", members=1, probabilistic=True))
    register_detector("PEDM-ensdet", _pedm_factory("PEDM-ensdet", probabilistic=False))


#: the calibrated alarms built on PEDM's fit, as the generalisation panel builds them
PEDM_ALARMS = ("monitor", "PEDM per-step", "PEDM + CUSUM")
#: the calibrated alarms: benchmark columns that need ``calibration_episodes`` (see the module docstring)
ALARMS = PEDM_ALARMS + ("DEXTER+C",)


def _dexter_cusum(inputs: DetectorInputs) -> DEXTERCusum:
    """DEXTER+C on the fitted DEXTER: CUSUM standardised on one calibration half, thresholded on the other."""
    cusum = DEXTERCusum(copy.deepcopy(inputs.base)).fit(inputs.standardise)
    return cusum.calibrate(inputs.threshold, target=inputs.rate)


def _register_alarms() -> None:
    for name in PEDM_ALARMS:
        _REGISTRY[name] = DetectorSpec(name, _pedm_factory("PEDM"), "PEDM", calibrated=get_panel_detector(name))
    _REGISTRY["DEXTER+C"] = DetectorSpec("DEXTER+C", _REGISTRY["DEXTER"].factory, "DEXTER", calibrated=_dexter_cusum)


def _baseline_factory(name: str, make) -> Factory:
    def build(task: str, config: BenchmarkConfig) -> OODDetector:
        seeded = {"seed": config.seed} if "seed" in make().get_params() else {}
        return make(**seeded, **config.params.get(name, {}))

    return build


def _register_baselines() -> None:
    """Entries for the paper's baselines (``torchrl_ood.detectors.BASELINES``: name -> keyword factory)."""
    for name, make in BASELINES.items():
        register_detector(name, _baseline_factory(name, make))


def _register_peers() -> None:
    """The peers beside the paper's baselines: DEXTER (catch22 features by default) and EpisodeMeanRBF."""
    register_detector("DEXTER", _baseline_factory("DEXTER", partial(DEXTER, features="catch22")))
    register_detector("EpisodeMeanRBF", _baseline_factory("EpisodeMeanRBF", EpisodeMeanRBF))


def get_detector_spec(name: str) -> DetectorSpec:
    """The registry entry called ``name``; an unknown name raises ``ValueError`` listing the known ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown detector {name!r}; registered: {', '.join(_REGISTRY)}") from None


def registered_detectors() -> list[str]:
    """Names of every registered detector."""
    return list(_REGISTRY)


_register_pedm()
_register_baselines()
_register_peers()
_register_alarms()
