"""The suite's perturbation scenarios: every (task, scenario, severity) with its parameters.

Semantic scenarios follow the paper's Table 6 (five disturbances x minor / severe) on the gymnasium tasks and their
dm-control counterparts; sensor scenarios follow the sensor-noise benchmark (paper Table 3, one level, listed as
``"severe"``) on InvertedPendulum-v5, HalfCheetah-v5, Hopper-v5, Walker2d-v5, Ant-v5 and Reacher3D. Adaptations to
our envs:

- Bodies: the paper's "front foot" is ``ffoot`` (both cheetahs), "forearm" is ``r_forearm_link`` (Pusher-v5),
  ``body1`` (Reacher-v5), ``forearm`` (Reacher3D) and ``hand`` (dm reacher), "pole" is ``pole`` / ``pole_1``
  (dm cartpole).
- Reacher force: the paper pushes Reacher3D's forearm along z. Reacher-v5 and dm reacher are planar (two hinges
  about z), so a z force cannot move them (a silent no-op). We keep the paper's magnitudes (0.5 / 5 N) and turn the
  force into the arm's plane along -y: perpendicular to the arm at its rest pose (the arm starts along +x), so it
  torques both joints from the first perturbed step, like the paper's pull does on the 3-D arm.
- Reacher3D (``reacher3d``, our seven-joint arm, :mod:`torchrl_ood.envs.reacher3d`): Reacher's magnitudes and the
  paper's force as published, on ``forearm`` along -z (0.5 / 5 N; the forearm weighs 0.9 kg). Its sensor scenarios
  (not in the benchmark) take HalfCheetah's noise (0, 0.12) and calibration 1.25 and CartPole's drift t / 5000.
- Reacher action offset: minor +0.01 (appendix and code agree), severe -0.5 (the authors' code, which produced the
  published numbers; the appendix prints 0.5).
- Sensor parameters for InvertedPendulum-v5 are the benchmark's CartPole ones.
- Hopper-v5 (not in the paper's Table 6; added so a fallback can be measured on a body that falls): HalfCheetah's
  magnitudes (mass and action factor 1.01 / 1.5, offset and noise std 0.01 / 0.2), the force on the ``torso``
  along -x (a backward push, -0.1 / -15 N; the body weighs 15.8 kg).

Example:
    >>> from torchrl_ood.envs import list_scenarios
    >>> [s.scenario for s in list_scenarios("pusher", severity="severe")]
    ['body_mass', 'action_factor', 'action_offset', 'action_noise', 'force']
"""
from __future__ import annotations

from dataclasses import dataclass, field

from torchrl.envs import Transform

from torchrl_ood.envs.tasks import get_task
from torchrl_ood.transforms.perturbations.ar_noise import ARObservationNoise, ARStateNoise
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
    # The paper's Reacher3D magnitudes, its forearm force along -z as published: the arm is 3-D and holds itself
    # up against gravity, so a z force acts.
    "reacher3d": dict(mass=(1.01, 1.5), factor=(1.01, 1.5), offset=(0.01, -0.5), std=(0.01, 1.0), body="forearm",
                      force=(_force(0, 0, -0.5), _force(0, 0, -5))),
}
_SEMANTIC["hopper"] = {**_SEMANTIC["halfcheetah"], "body": "torso"}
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
    # Not in the benchmark: HalfCheetah's noise and calibration (angles and velocities of a similar scale), CartPole's
    # drift constant (a short episode: +0.03 after 150 steps).
    "reacher3d": ((0.0, 0.12), 1.25, 5000.0),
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


# ---- time-correlated noise (DEXTER's ARNO / ARNS / ARTS) ------------------------------------------------------
AR_MODES = ("arno", "arns", "arts")
AR_LAGS = {"lag1": (1.0, 0.0), "lag2": (0.0, 1.0)}  # times the task's phi (0.95 or -0.95)
AR_STRENGTHS = ("light", "medium", "strong")
# DEXTER's strengths (light, medium, strong) per task and mode, with the per-dimension scale they multiply.
# cartpole: DEXTER's CartPole per-dimension scales, reordered to InvertedPendulum-v5's observation (x, theta, x_dot,
#   theta_dot) and state (qpos x, theta; qvel x_dot, theta_dot); phi = +0.95 (DEXTER's discrete envs negate the
#   configured 0.95 before ArmaProcess).
# reacher: no per-dimension scale (DEXTER's Reacher); ARNS on the two joint angles (not the target's position);
#   phi = -0.95 (DEXTER's continuous env passes 0.95 to ArmaProcess unchanged).
# halfcheetah (not in DEXTER): Reacher's strengths times the nominal standard deviation of each observation
#   dimension (shipped TD3 policy, 3 x 1000 steps, seed 0); ARNS on the 8 observed qpos coordinates (rootz, rooty and
#   the 6 joints; rootx is not observed and moves nothing), scaled by the std of their observations; phi = +0.95.
_CHEETAH_STD = (0.06, 0.153, 0.474, 0.318, 0.326, 0.264, 0.522, 0.328, 1.222, 0.832, 2.096, 9.442, 7.42, 10.276,
                8.161, 16.193, 8.186)
_AR = {
    "cartpole": dict(phi=0.95, arno=((1.5, 5.0, 7.0), (0.1875, 0.0625, 0.125, 0.1)),
                     arns=((1.0, 10.0, 17.5), (0.00625, 0.0015, 0.01125, 0.0125)), arts=((1.0,) * 3, (1.0,))),
    "reacher": dict(phi=-0.95, arno=((0.4, 0.6, 2.0), (1.0,)), arns=((0.1, 0.15, 0.17), (1.0, 1.0, 0.0, 0.0))),
    "halfcheetah": dict(phi=0.95, arno=((0.4, 0.6, 2.0), _CHEETAH_STD),
                        arns=((0.1, 0.15, 0.17), (0.0,) + _CHEETAH_STD[:8])),
}


@dataclass(frozen=True)
class ARNoiseScenario:
    """One time-correlated-noise scenario: white noise of the strength before the onset, AR noise after it.

    Attributes:
        task: the task name.
        mode: ``"arno"``, ``"arns"`` or ``"arts"``.
        lag: ``"lag1"`` or ``"lag2"``.
        strength: ``"light"``, ``"medium"`` or ``"strong"``.
        coefficients: the AR coefficients (phi) of the transform.
        scale: the noise scale per dimension.

    Example:
        >>> s = get_ar_scenario("reacher", "arno", "lag2", "light")
        >>> s.coefficients, s.scale[:2]
        ((0.0, -0.95), (0.4,))
    """

    task: str
    mode: str
    lag: str
    strength: str
    coefficients: tuple
    scale: tuple

    @property
    def name(self) -> str:
        return f"{self.mode}-{self.lag}-{self.strength}"

    def build(self, schedule: InjectionSchedule | None = None, seed: int | None = None):
        """The transform; the detectors' nominal data: ``schedule=InjectionSchedule(step=<beyond the horizon>)``."""
        if self.mode == "arns":
            return ARStateNoise(self.coefficients, self.scale, seed=seed, schedule=schedule)
        return ARObservationNoise(self.coefficients, self.scale, replace=self.mode == "arts", seed=seed,
                                  schedule=schedule)


def get_ar_scenario(task: str, mode: str, lag: str, strength: str = "medium") -> ARNoiseScenario:
    """The AR-noise scenario of ``task``; unknown names raise ``ValueError`` listing the valid ones.

    Example:
        >>> get_ar_scenario("halfcheetah", "arns", "lag1", "strong").scale[:3]  # 0.17 x nominal std; rootx 0
        (0.0, 0.0102, 0.02601)
    """
    if task not in _AR:
        raise ValueError(f"no AR-noise scenarios for task {task!r}; tasks: {', '.join(_AR)}")
    for name, value, valid in (("mode", mode, [m for m in AR_MODES if m in _AR[task]]), ("lag", lag, list(AR_LAGS)),
                               ("strength", strength, list(AR_STRENGTHS))):
        if value not in valid:
            raise ValueError(f"unknown {name} {value!r} for {task}; valid: {', '.join(valid)}")
    strengths, unit = _AR[task][mode]
    level = strengths[AR_STRENGTHS.index(strength)]
    phi = tuple(round(_AR[task]["phi"] * c, 6) + 0.0 for c in AR_LAGS[lag])
    phi = phi[:1] if lag == "lag1" else phi
    return ARNoiseScenario(task, mode, lag, strength, phi, tuple(round(level * u, 6) for u in unit))


def scenarios_markdown() -> str:
    """The scenario catalogue as a markdown table (one row per task and scenario, minor and severe side by side)."""
    lines = ["| task | scenario | kind | minor | severe |", "|---|---|---|---|---|"]
    for task in dict.fromkeys(s.task for s in SCENARIOS.values()):
        for name in _ORDER:
            levels = {s.severity: s for s in list_scenarios(task, name)}
            if levels:
                kind = next(iter(levels.values())).kind
                cells = [format_parameters(levels[v].parameters) if v in levels else "-" for v in SEVERITIES]
                lines.append(f"| {task} | {name} | {kind} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def format_parameters(parameters: dict) -> str:
    """A scenario's parameters as ``name=value, ...`` (``-`` for none)."""
    return ", ".join(f"{k}={v}" for k, v in parameters.items()) or "-"
