"""The generalisation panel's spec: its envs, faults, sizes, and the design / report split of (env, fault) pairs.

The panel measures detectors on envs nobody tuned them for (issue 26). Every env runs at its natural horizon
capped at :data:`HORIZON_CAP` steps; every fault is generic (defined for any MuJoCo env from its model) and
switches on at a step drawn uniformly in ``[H // 10, H // 2)`` of the capped horizon ``H``.

The split is fixed before any tuning: within each env, the faults are ranked by
``sha256(f"{SPLIT_SEED}/{env}/{fault}")`` and the first ``n // 2`` go to the **design** half, the others to the
**report** half. Methods are tuned on the design half only; pages report the report half. Ranking by a hash of the
pair (not a shuffle of a list) keeps every existing pair on its side when an env or a fault is added; changing
:data:`SPLIT_SEED` or the rule needs a stated reason on the panel page. The split is committed in
``docs/data/panel/split.json`` (written by ``torchrl-ood panel --write-split``).

Example:
    >>> from torchrl_ood.benchmark.panel import ENVS, FAULTS, split
    >>> halves = split()
    >>> sorted(set(halves.values()))
    ['design', 'report']
    >>> sum(side == "design" for (env, _), side in halves.items() if env == "halfcheetah") == len(FAULTS) // 2
    True
    >>> ENVS["dm-cheetah"].horizon, ENVS["reacher"].horizon
    (200, 50)
"""
from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field

HORIZON_CAP = 200
SPLIT_SEED = 26
SPLIT_RULE = ("within each env, faults ranked by sha256('{seed}/{env}/{fault}') (hex, ascending); the first "
              "n // 2 are the design half, the rest the report half")
ONSET_RULE = "uniform over [H // 10, H // 2) of the capped horizon H, drawn per episode from the episode seed"


@dataclass(frozen=True)
class PanelEnv:
    """One env of the panel.

    Attributes:
        name: the panel's name for it (``"hopper"``, ``"dm-hopper"``).
        env_id: gymnasium id (``"Hopper-v5"``) or dm-control ``"domain/task"``.
        backend: ``"gym"`` or ``"dm_control"``.
        natural_horizon: the env's own time limit (gymnasium's ``max_episode_steps``, dm-control's 1000 steps).
        env_kwargs: extra arguments of the env (``terminate_when_unhealthy=False``: a locomotion env with a
            random-weight policy would otherwise end before most onsets).
        shipped: the suite task whose shipped TD3 policy acts in this env, if any.
    """

    name: str
    env_id: str
    backend: str
    natural_horizon: int
    env_kwargs: dict = field(default_factory=dict)
    shipped: str | None = None

    @property
    def horizon(self) -> int:
        """The episode length used: the natural horizon capped at :data:`HORIZON_CAP`."""
        return min(self.natural_horizon, HORIZON_CAP)

    @property
    def onset_range(self) -> tuple[int, int]:
        """``(low, high)``: onsets are drawn uniformly in ``[low, high)`` (see :func:`onset_range`)."""
        return onset_range(self.horizon)


def onset_range(horizon: int) -> tuple[int, int]:
    """``(horizon // 10, horizon // 2)`` (at least one step wide): the onset range of episodes of ``horizon`` steps."""
    low = max(1, horizon // 10)
    return low, max(low + 1, horizon // 2)


_ALIVE = {"terminate_when_unhealthy": False}

ENVS: dict[str, PanelEnv] = {e.name: e for e in [
    PanelEnv("inverted-pendulum", "InvertedPendulum-v5", "gym", 1000, shipped="cartpole"),
    PanelEnv("inverted-double-pendulum", "InvertedDoublePendulum-v5", "gym", 1000),
    PanelEnv("reacher", "Reacher-v5", "gym", 50, shipped="reacher"),
    PanelEnv("pusher", "Pusher-v5", "gym", 100, shipped="pusher"),
    PanelEnv("swimmer", "Swimmer-v5", "gym", 1000),
    PanelEnv("hopper", "Hopper-v5", "gym", 1000, _ALIVE, shipped="hopper"),
    PanelEnv("walker2d", "Walker2d-v5", "gym", 1000, _ALIVE),
    PanelEnv("halfcheetah", "HalfCheetah-v5", "gym", 1000, shipped="halfcheetah"),
    PanelEnv("ant", "Ant-v5", "gym", 1000, _ALIVE),
    PanelEnv("humanoid", "Humanoid-v5", "gym", 1000, _ALIVE),
    PanelEnv("dm-cartpole", "cartpole/balance", "dm_control", 1000, shipped="dm-cartpole"),
    PanelEnv("dm-reacher", "reacher/easy", "dm_control", 1000),
    PanelEnv("dm-walker", "walker/walk", "dm_control", 1000),
    PanelEnv("dm-cheetah", "cheetah/run", "dm_control", 1000),
    PanelEnv("dm-finger", "finger/spin", "dm_control", 1000),
    PanelEnv("dm-fish", "fish/swim", "dm_control", 1000),
    PanelEnv("dm-hopper", "hopper/hop", "dm_control", 1000),
    PanelEnv("dm-acrobot", "acrobot/swingup", "dm_control", 1000),
    PanelEnv("dm-pendulum", "pendulum/swingup", "dm_control", 1000),
]}


@dataclass(frozen=True)
class Fault:
    """One generic fault: its name, family and stated severity (built per env by
    :func:`torchrl_ood.benchmark.panel_faults.build_fault`)."""

    name: str
    family: str
    severity: str


FAULTS: dict[str, Fault] = {f.name: f for f in [
    Fault("actuator_gain", "actuator", "every actuator's command × 0.4 (ActionFactor 0.4)"),
    Fault("body_mass", "physics", "every body's mass and inertia × 2 (BodyMassFactor 2)"),
    Fault("joint_damping", "physics", "damping of every hinge / slide joint × 5 where nonzero; where zero, set to "
          "5 × d0, d0 the model's median nonzero hinge / slide damping (1.0 if none); free joints unchanged"),
    Fault("friction", "physics", "sliding friction of every geom × 0.2 (slippery; acts only where there are contacts)"),
    Fault("push", "physics", "a constant force of 0.25 × the model's total weight (total mass × 9.81 N) on the body "
          "and world axis along which the joints move a body's centre of mass most (largest row norm of its "
          "centre-of-mass Jacobian at the first reset)"),
    Fault("action_offset", "actuator", "+ 0.3 × the half-range on every action dimension (clipped to the bounds)"),
    Fault("action_noise", "actuator", "Gaussian noise of std 0.3 × the half-range on every action dimension (clipped)"),
    Fault("sensor_offset", "sensor", "one observation dimension (drawn per episode) + 2 × its nominal std"),
    Fault("sensor_noise", "sensor", "one observation dimension (drawn per episode) + Gaussian noise of std 1 × its "
          "nominal std"),
    Fault("sensor_dead", "sensor", "one observation dimension (drawn per episode) reads 0 (a dead sensor)"),
]}


def get_env(name: str) -> PanelEnv:
    """The panel env called ``name``; an unknown name raises ``ValueError`` listing the valid ones."""
    if name not in ENVS:
        raise ValueError(f"unknown panel env {name!r}; valid: {', '.join(ENVS)}")
    return ENVS[name]


def get_fault(name: str) -> Fault:
    """The panel fault called ``name``; an unknown name raises ``ValueError`` listing the valid ones."""
    if name not in FAULTS:
        raise ValueError(f"unknown panel fault {name!r}; valid: {', '.join(FAULTS)}")
    return FAULTS[name]


def _rank(seed: int, env: str, fault: str) -> str:
    return hashlib.sha256(f"{seed}/{env}/{fault}".encode()).hexdigest()


def split(envs=None, faults=None, seed: int = SPLIT_SEED) -> dict[tuple[str, str], str]:
    """``{(env, fault): "design" | "report"}`` by :data:`SPLIT_RULE` (all envs and faults by default).

    The side of a pair depends only on the seed, its env and the faults of that env, never on the other envs.
    """
    envs = list(ENVS) if envs is None else [get_env(e).name for e in envs]
    faults = list(FAULTS) if faults is None else [get_fault(f).name for f in faults]
    halves = {}
    for env in envs:
        ranked = sorted(faults, key=lambda f: _rank(seed, env, f))
        for i, fault in enumerate(ranked):
            halves[env, fault] = "design" if i < len(ranked) // 2 else "report"
    return halves


def split_record(seed: int = SPLIT_SEED) -> dict:
    """The split as committed data: seed, rule, the env and fault specs, and the lists of each half."""
    halves = split(seed=seed)
    return {
        "seed": seed, "rule": SPLIT_RULE, "onset": ONSET_RULE, "horizon_cap": HORIZON_CAP,
        "envs": {name: {**asdict(e), "horizon": e.horizon, "onset_range": list(e.onset_range)}
                 for name, e in ENVS.items()},
        "faults": {name: asdict(f) for name, f in FAULTS.items()},
        "design": sorted(f"{e}/{f}" for (e, f), side in halves.items() if side == "design"),
        "report": sorted(f"{e}/{f}" for (e, f), side in halves.items() if side == "report"),
    }
