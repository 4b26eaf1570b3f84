"""The benchmark's configuration: what to run, how many episodes, which seeds; saved with every result.

A :class:`BenchmarkConfig` fully determines a run: every episode's env seed is derived from ``seed`` and the
episode's place in the protocol (:meth:`BenchmarkConfig.episode_seed`), detectors are seeded from ``seed`` too, so
rerunning the saved ``config.json`` reproduces the run.

Example:
    >>> from torchrl_ood.benchmark.config import BenchmarkConfig
    >>> cfg = BenchmarkConfig(tasks=["cartpole"], scenarios=["force"], severities=["severe"], episodes=2)
    >>> [cell.key for cell in cfg.scenario_cells("cartpole")]
    ['force-severe']
    >>> BenchmarkConfig.from_json(cfg.to_json()) == cfg
    True
"""
from __future__ import annotations

import dataclasses
import json
import zlib
from dataclasses import dataclass, field
from typing import NamedTuple

from torchrl_ood.envs import get_task, list_scenarios
from torchrl_ood.envs.scenarios import SEMANTIC_SCENARIOS, SENSOR_SCENARIOS, SEVERITIES

DEFAULT_DETECTORS = ("PEDM", "PEDM-pdf", "PEDM-cdf", "PEDM-var", "PEDM-mean", "PEDM-median", "PEDM-max",
                     "PEDM-1det", "PEDM-1prob", "PEDM-ensdet")
DEFAULT_MAGNITUDES = (0.0, 0.05, 0.1, 0.25, 0.5, 1.0, 1.5)


class ScenarioCell(NamedTuple):
    """One perturbed test condition of a task: a suite scenario at a severity, optionally at a force magnitude.

    Example:
        >>> ScenarioCell("force", "severe", 0.5).key
        'force-severe@0.5'
    """

    scenario: str
    severity: str
    magnitude: float | None = None

    @property
    def key(self) -> str:
        base = f"{self.scenario}-{self.severity}"
        return base if self.magnitude is None else f"{base}@{self.magnitude:g}"


@dataclass
class BenchmarkConfig:
    """What a benchmark run evaluates (paper §6 protocol, scaled by the episode counts).

    Attributes:
        tasks: suite task names (``torchrl_ood.envs.TASKS``).
        scenarios: scenario names; sensor scenarios apply to tasks of the sensor suite only.
        severities: ``"minor"`` and / or ``"severe"`` (sensor scenarios have the single level ``"severe"``).
        detectors: names in the detector registry (:mod:`torchrl_ood.benchmark.registry`).
        episodes: perturbed episodes per scenario cell (paper: 100), also the number of fully nominal test episodes.
        nominal_episodes: nominal episodes to fit on (paper: 50), split by episode into fit / validation.
        validation_fraction: share of the nominal episodes held out for model selection and thresholds (paper: 0.1).
        magnitudes: force magnitudes of the severe ``force`` scenario swept for Fig. 4 (empty: no sweep).
        policy: ``"shipped"`` (the task's TD3 actor), ``"random"`` or a policy file.
        seed: master seed of episodes and detectors.
        pedm: PEDM constructor overrides for every PEDM variant (e.g. ``{"max_epochs": 2}``).
        params: constructor overrides per registry name (e.g. ``{"LSTM": {"max_epochs": 20}}``).
        k: factor of the ``k_max`` threshold rule (paper: 1.5).
        collect_batch: episodes stepped together as sub-envs of one ``SerialEnv`` while collecting (their seeds
            and injection steps do not depend on it; with a random policy the drawn actions do).
        calibration_episodes: nominal episodes apart from the fit and test episodes (``"nominal-cal"``) that the
            calibrated alarms (``monitor``, ``PEDM per-step``, ``PEDM + CUSUM``) standardise and set their
            threshold on; 0 (default): none collected, and no alarm column can run.
        false_alarm_rate: the per-episode false-alarm budget the calibrated alarms are calibrated to.

    Example:
        >>> from torchrl_ood.benchmark import BenchmarkConfig
        >>> config = BenchmarkConfig(tasks=["cartpole"], scenarios=["force"], severities=["severe"], episodes=2)
        >>> BenchmarkConfig.from_json(config.to_json()) == config, len(config.scenario_cells("cartpole"))
        (True, 1)
    """

    tasks: list[str] = field(default_factory=lambda: ["cartpole"])
    scenarios: list[str] = field(default_factory=lambda: list(SEMANTIC_SCENARIOS + SENSOR_SCENARIOS))
    severities: list[str] = field(default_factory=lambda: list(SEVERITIES))
    detectors: list[str] = field(default_factory=lambda: list(DEFAULT_DETECTORS))
    episodes: int = 10
    nominal_episodes: int = 20
    validation_fraction: float = 0.1
    magnitudes: list[float] = field(default_factory=list)
    policy: str = "shipped"
    seed: int = 0
    pedm: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    k: float = 1.5
    collect_batch: int = 10
    calibration_episodes: int = 0
    false_alarm_rate: float = 0.05

    def __post_init__(self):
        for name in self.tasks:
            get_task(name)
        if self.collect_batch < 1:
            raise ValueError(f"collect_batch must be >= 1, got {self.collect_batch}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.calibration_episodes < 0:
            raise ValueError(f"calibration_episodes must be >= 0, got {self.calibration_episodes}")
        if not 0.0 < self.false_alarm_rate < 1.0:
            raise ValueError(f"false_alarm_rate must be in (0, 1), got {self.false_alarm_rate}")
        if self.validation_episodes() >= self.nominal_episodes:
            raise ValueError(f"need more than {self.validation_episodes()} nominal episodes to hold some out, "
                             f"got {self.nominal_episodes}")

    def validation_episodes(self) -> int:
        """Nominal episodes held out (at least one)."""
        return max(1, round(self.validation_fraction * self.nominal_episodes))

    def scenario_cells(self, task: str) -> list[ScenarioCell]:
        """The (scenario, severity[, magnitude]) cells this config runs on ``task``, in suite order."""
        cells = [ScenarioCell(s.scenario, s.severity) for s in list_scenarios(task)
                 if s.scenario in self.scenarios and s.severity in self.severities]
        if self.magnitudes and list_scenarios(task, "force", "severe"):
            cells += [ScenarioCell("force", "severe", float(m)) for m in self.magnitudes]
        return cells

    def episode_seed(self, task: str, condition: str, index: int) -> int:
        """Env seed of episode ``index`` of ``condition`` (``"nominal-fit"``, ``"nominal-cal"``, ``"nominal"`` or a
        cell key)."""
        return zlib.crc32(f"{self.seed}/{task}/{condition}/{index}".encode()) % (2**31)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "BenchmarkConfig":
        return cls(**json.loads(text))
