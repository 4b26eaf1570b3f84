"""The suite's perturbation scenarios: every (task, scenario, severity) with its parameters.

Semantic scenarios follow the paper's Table 6 (five disturbances x minor / severe) on the gymnasium tasks and their
dm-control counterparts; sensor scenarios follow the sensor-noise benchmark (paper Table 3, one level, listed as
``"severe"``) on InvertedPendulum-v5, HalfCheetah-v5, Hopper-v5, Walker2d-v5 and Ant-v5. Adaptations to our envs:

- Bodies: the paper's "front foot" is ``ffoot`` (both cheetahs), "forearm" is ``r_forearm_link`` (Pusher-v5),
  ``body1`` (Reacher-v5) and ``hand`` (dm reacher), "pole" is ``pole`` / ``pole_1`` (dm cartpole).
- Reacher force: the paper pushes Reacher3D's forearm along z. Reacher-v5 and dm reacher are planar (two hinges
  about z), so a z force cannot move them (a silent no-op). We keep the paper's magnitudes (0.5 / 5 N) and turn the
  force into the arm's plane along -y: perpendicular to the arm at its rest pose (the arm starts along +x), so it
  torques both joints from the first perturbed step, like the paper's pull does on the 3-D arm.
- Reacher action offset: minor +0.01 (appendix and code agree), severe -0.5 (the authors' code, which produced the
  published numbers; the appendix prints 0.5).
- Sensor parameters for InvertedPendulum-v5 are the benchmark's CartPole ones.

Example:
    >>> from torchrl_ood.envs import list_scenarios
    >>> [s.scenario for s in list_scenarios("pusher", severity="severe")]
    ['body_mass', 'action_factor', 'action_offset', 'action_noise', 'force']
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field

from torchrl.envs import Transform

from torchrl_ood.envs.tasks import get_task
from torchrl_ood.transforms.perturbations import (
    ActionFactor,
    ActionNoise,
    ActionOffset,
    BodyMassFactor,
    ExternalForce,
    InjectionSchedule,
    SensorCalibration,
    SensorDrift,
    SensorNoise,
    SensorShutdown,
)

SEVERITIES = ("minor", "severe")
SEMANTIC_SCENARIOS = ("body_mass", "action_factor", "action_offset", "action_noise", "force")
SENSOR_SCENARIOS = ("sensor_noise", "sensor_shutdown", "sensor_calibration", "sensor_drift")
_ORDER = list(SEMANTIC_SCENARIOS + SENSOR_SCENARIOS)


@dataclass(frozen=True)
class Scenario:
    """One perturbation scenario of the suite.

    Attributes:
        task: the task name (``"halfcheetah"``).
        scenario: the scenario name (``"force"``).
        severity: ``"minor"`` or ``"severe"``.
        parameters: the perturbation's constructor arguments.
        kind: ``"action"``, ``"physics"`` or ``"sensor"``.

    Example:
        >>> from torchrl_ood.envs import get_scenario
        >>> get_scenario("halfcheetah", "force", "severe").parameters
        {'body': 'ffoot', 'force': (-15.0, 0.0, 0.0, 0.0, 0.0, 0.0)}
    """

    task: str
    scenario: str
    severity: str
    parameters: dict = field(hash=False)
    kind: str = ""

    def build(self, schedule: InjectionSchedule | None = None, seed: int | None = None) -> Transform:
        """The perturbation transform of this scenario (``seed`` seeds its noise / drawn dimensions)."""
        cls = _TRANSFORMS[self.scenario]
        kwargs = dict(self.parameters)
        if self.scenario in _SEEDED:
            kwargs["seed"] = seed
        return cls(**kwargs, schedule=schedule)


_TRANSFORMS = {
    "body_mass": BodyMassFactor,
    "action_factor": ActionFactor,
    "action_offset": ActionOffset,
    "action_noise": ActionNoise,
    "force": ExternalForce,
    "sensor_noise": SensorNoise,
    "sensor_shutdown": SensorShutdown,
    "sensor_calibration": SensorCalibration,
    "sensor_drift": SensorDrift,
}
_SEEDED = {"action_noise", "sensor_noise", "sensor_shutdown", "sensor_calibration", "sensor_drift"}
_KIND = {"body_mass": "physics", "force": "physics", "action_factor": "action", "action_offset": "action",
         "action_noise": "action", **{s: "sensor" for s in SENSOR_SCENARIOS}}


def _force(*values: float) -> tuple[float, ...]:
    return tuple(float(v) for v in values) + (0.0,) * (6 - len(values))


# Paper Table 6 (minor, severe) per task.
_SEMANTIC = {
    "cartpole": dict(mass=(1.01, 1.5), factor=(1.01, 1.5), offset=(0.01, 0.2), std=(0.01, 0.2), body="pole",
                     force=(_force(-0.1), _force(-10))),
    "halfcheetah": dict(mass=(1.01, 1.5), factor=(1.01, 1.5), offset=(0.01, 0.2), std=(0.01, 0.2), body="ffoot",
                        force=(_force(-0.1), _force(-15))),
    "pusher": dict(mass=(1.01, 2.0), factor=(1.01, 2.0), offset=(0.01, 0.3), std=(0.01, 0.3),
                   body="r_forearm_link", force=(_force(-0.5), _force(-1.5))),
    "reacher": dict(mass=(1.01, 1.5), factor=(1.01, 1.5), offset=(0.01, -0.5), std=(0.01, 1.0), body="body1",
                    force=(_force(0, -0.5), _force(0, -5))),
}
_SEMANTIC["dm-cartpole"] = {**_SEMANTIC["cartpole"], "body": "pole_1"}
_SEMANTIC["dm-cheetah"] = {**_SEMANTIC["halfcheetah"], "body": "ffoot"}
_SEMANTIC["dm-reacher"] = {**_SEMANTIC["reacher"], "body": "hand"}

# Sensor-noise benchmark (paper Table 3): (mean, std), calibration factor, drift constant c (+ t / c).
_SENSOR = {
    "cartpole": ((1.0, 2.0), 3.0, 5000.0),
    "halfcheetah": ((0.0, 0.12), 1.25, 50000.0),
    "hopper": ((0.0, 1.0), 1.25, 50000.0),
    "walker2d": ((0.0, 0.12), 1.25, 50000.0),
    "ant": ((0.0, 1.0), 2.0, 10000.0),
}


def _build_table() -> dict[tuple[str, str, str], Scenario]:
    table: dict[tuple[str, str, str], Scenario] = {}

    def add(task, scenario, severity, **parameters):
        table[task, scenario, severity] = Scenario(task, scenario, severity, parameters, _KIND[scenario])

    for task, p in _SEMANTIC.items():
        for level, sev in enumerate(SEVERITIES):
            add(task, "body_mass", sev, factor=p["mass"][level])
            add(task, "action_factor", sev, factor=p["factor"][level])
            add(task, "action_offset", sev, offset=p["offset"][level])
            add(task, "action_noise", sev, std=p["std"][level])
            add(task, "force", sev, body=p["body"], force=p["force"][level])
    for task, ((mean, std), factor, c) in _SENSOR.items():
        add(task, "sensor_noise", "severe", mean=mean, std=std)
        add(task, "sensor_shutdown", "severe")
        add(task, "sensor_calibration", "severe", factor=factor)
        add(task, "sensor_drift", "severe", c=c)
    return table


SCENARIOS: dict[tuple[str, str, str], Scenario] = _build_table()


def list_scenarios(task: str | None = None, scenario: str | None = None,
                   severity: str | None = None) -> list[Scenario]:
    """Every scenario of the suite (optionally filtered), each with its task, name, severity and parameters.

    Example:
        >>> len(list_scenarios("halfcheetah"))  # 5 semantic x 2 severities + 4 sensor
        14
    """
    return [s for s in SCENARIOS.values()
            if (task is None or s.task == task) and (scenario is None or s.scenario == scenario)
            and (severity is None or s.severity == severity)]


def get_scenario(task: str, scenario: str, severity: str = "severe") -> Scenario:
    """The :class:`Scenario` for ``(task, scenario, severity)``; unknown names raise ``ValueError`` listing valid ones.

    Example:
        >>> get_scenario("reacher", "force", "minor").parameters["body"]
        'body1'
    """
    get_task(task)  # unknown task: lists the tasks
    names = sorted({s.scenario for s in SCENARIOS.values() if s.task == task}, key=_ORDER.index)
    if scenario not in names:
        raise ValueError(f"unknown scenario {scenario!r} for task {task!r}; valid scenarios: {', '.join(names)}")
    levels = [s.severity for s in SCENARIOS.values() if s.task == task and s.scenario == scenario]
    if severity not in levels:
        raise ValueError(
            f"unknown severity {severity!r} for {task}/{scenario}; valid severities: {', '.join(levels)}"
        )
    return SCENARIOS[task, scenario, severity]


# ---- CLI: `torchrl-ood scenarios` --------------------------------------------------------------------------
def _format_parameters(parameters: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in parameters.items()) or "-"


def _cli(args) -> int:
    rows = list_scenarios(args.task, args.scenario, args.severity)
    if args.json:
        print(json.dumps([{"task": s.task, "scenario": s.scenario, "severity": s.severity, "kind": s.kind,
                           "parameters": s.parameters} for s in rows], indent=2))
        return 0
    header = ("task", "scenario", "severity", "kind", "parameters")
    table = [header] + [(s.task, s.scenario, s.severity, s.kind, _format_parameters(s.parameters)) for s in rows]
    widths = [max(len(r[i]) for r in table) for i in range(len(header) - 1)]
    for r in table:
        print("  ".join(c.ljust(w) for c, w in zip(r[:-1], widths)) + "  " + r[-1])
    return 0


def register_cli(subparsers) -> None:
    """Add ``torchrl-ood scenarios``: list every scenario of the suite with its parameters."""
    p = subparsers.add_parser("scenarios", help="list the perturbation scenarios of the task suite",
                              description="List every (task, scenario, severity) with its perturbation parameters.")
    p.add_argument("--task", help="only this task")
    p.add_argument("--scenario", help="only this scenario")
    p.add_argument("--severity", choices=SEVERITIES, help="only this severity")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_cli)
