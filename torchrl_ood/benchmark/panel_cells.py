"""Run the panel: per (env, policy), collect its episodes, fit its PEDM and measure each detector — cached, resumable.

Everything is stored under one run directory ``OUT``::

    OUT/config.json                          the sizes (a rerun with other sizes is refused)
    OUT/episodes/ENV/POLICY/CONDITION.pt     nominal-train / nominal-cal / nominal-test, and one per fault
    OUT/models/ENV/POLICY/pedm.pt            the (env, policy)'s PEDM
    OUT/results/ENV/POLICY/DETECTOR.json     held-out false alarms and one row per fault measured so far

A rerun skips what is stored; a new detector or fault reuses the stored episodes and models. Perturbed episodes
that end before their onset (the fault never switched on) are dropped and counted (``ended_before_onset``).
Episode ``i`` of a condition is seeded with ``crc32("panel/ENV/POLICY/CONDITION/i")``: the env, the onset, the
fault's noise and its sensor dimension; the policy's noise runs on its own seeded stream.

Example:
    >>> import tempfile
    >>> from torchrl_ood.benchmark.panel_cells import PanelConfig, pair_job
    >>> cfg = PanelConfig(envs=["reacher"], faults=["actuator_gain"], random_policies=1, train=2, calibration=24,
    ...                   held_out=2, per_fault=2, max_steps=12, hidden=[8], members=2, max_epochs=1)
    >>> out = tempfile.mkdtemp()
    >>> pair_job(cfg.to_json(), out, "reacher", "random-0", ["PEDM per-step"])["computed"]
    ['PEDM per-step']
    >>> pair_job(cfg.to_json(), out, "reacher", "random-0", ["PEDM per-step"])["computed"]
    []
"""
from __future__ import annotations

import json
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDictBase

from torchrl_ood.benchmark.panel import FAULTS, get_env, get_fault, split
from torchrl_ood.benchmark.panel_detectors import DetectorInputs, get_panel_detector, slug
from torchrl_ood.benchmark.panel_faults import make_panel_env, perturbed_env
from torchrl_ood.benchmark.panel_policies import make_policy
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.evaluation import cell_row, false_alarm_row, flat_episodes
from torchrl_ood.monitor import split_calibration

NOMINAL = ("nominal-train", "nominal-cal", "nominal-test")
KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
        ("next", "ood_label"))


@dataclass
class PanelConfig:
    """Sizes of a panel run (``envs`` / ``faults`` / ``random_policies`` choose the cells, the rest the cost).

    Attributes:
        train, calibration, held_out: nominal episodes per (env, policy): PEDM training, calibration (split into
            standardisation / threshold halves), held-out false alarms.
        per_fault: perturbed episodes per (env, policy, fault).
        max_steps: episodes are ``min(horizon, max_steps)`` steps (the horizon is capped at ``HORIZON_CAP``).
        hidden, members, max_epochs: the PEDM of each (env, policy) (a fixed epoch budget, patience off).
        rate: the per-episode false-alarm budget of every detector. seed: PEDM, split and detector seed.
    """

    envs: list = field(default_factory=list)
    faults: list = field(default_factory=lambda: list(FAULTS))
    random_policies: int = 3
    train: int = 20
    calibration: int = 40
    held_out: int = 20
    per_fault: int = 10
    max_steps: int = 200
    hidden: list = field(default_factory=lambda: [64, 64])
    members: int = 5
    max_epochs: int = 100
    rate: float = 0.05
    seed: int = 0

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> PanelConfig:
        return cls(**json.loads(text))

    def sizes(self) -> dict:
        """The fields that episodes, models and results depend on (a stored run must match them)."""
        return {k: v for k, v in asdict(self).items() if k not in ("envs", "faults", "random_policies")}


def check_run_dir(out: Path, config: PanelConfig) -> None:
    """Write ``OUT/config.json``, or check that the stored sizes equal ``config``'s (``ValueError`` if not)."""
    path = Path(out) / "config.json"
    if path.exists():
        stored = json.loads(path.read_text())
        if stored != config.sizes():
            diff = {k: (stored.get(k), v) for k, v in config.sizes().items() if stored.get(k) != v}
            raise ValueError(f"{out} holds a panel run of other sizes (stored, asked): {diff}; use another --out")
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(config.sizes(), indent=1) + "\n")


def episode_seed(env: str, policy: str, condition: str, index: int) -> int:
    return zlib.crc32(f"panel/{env}/{policy}/{condition}/{index}".encode())


def _rollouts(make, seeds: list[int], policy, steps: int) -> list[TensorDictBase]:
    runs = []
    for seed in seeds:
        env = make(seed)
        env.set_seed(seed)
        with torch.no_grad():
            run = env.rollout(steps, policy, break_when_any_done=True)
        if env is not make.nominal:
            env.reset()  # restores the nominal model before the next episode's fault binds to it
        runs.append(run.select(*[k for k in KEYS if k in run.keys(True)]))
    return runs


class _Pair:
    """One (env, policy): its directories, nominal env and policy."""

    def __init__(self, config: PanelConfig, out: str, env: str, policy: str):
        self.config, self.env_name, self.policy_name = config, env, policy
        self.steps = min(get_env(env).horizon, config.max_steps)
        self.episodes = Path(out) / "episodes" / env / policy
        self.model = Path(out) / "models" / env / policy / "pedm.pt"
        self.results = Path(out) / "results" / env / policy
        self._env = self._policy = None

    def nominal_env(self):
        if self._env is None:
            self._env = make_panel_env(self.env_name, self.steps)
            self._policy, self.policy_record = make_policy(self.env_name, self.policy_name, self._env)
        return self._env

    def load(self, condition: str):
        return torch.load(self.episodes / f"{condition}.pt", weights_only=False)

    def collect(self, condition: str, count: int, obs_std=None) -> None:
        path = self.episodes / f"{condition}.pt"
        if path.exists():
            return
        env = self.nominal_env()
        seeds = [episode_seed(self.env_name, self.policy_name, condition, i) for i in range(count)]
        make = (lambda s: env) if obs_std is None else (
            lambda s: perturbed_env(env, condition, s, obs_std, horizon=self.steps))
        make.nominal = env
        runs = _rollouts(make, seeds, self._policy, self.steps)
        kept = [r for r in runs if obs_std is None or bool(r["next", "ood_label"].any())]
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"data": flat_episodes(kept) if kept else None, "seeds": seeds,
                    "ended_before_onset": len(runs) - len(kept)}, path)

    def observation_std(self) -> list[float]:
        """Each observation dimension's nominal std on the training episodes: the unit of the sensor faults."""
        return self.load("nominal-train")["data"]["observation"].std(0).clamp_min(1e-3).tolist()

    def pedm(self, train: TensorDictBase) -> PEDM:
        if self.model.exists():
            return PEDM.load(self.model)
        c = self.config
        pedm = PEDM.fit(train, seed=c.seed, progress=False, max_epochs=c.max_epochs, patience=c.max_epochs,
                        hidden=tuple(c.hidden), members=c.members)
        self.model.parent.mkdir(parents=True, exist_ok=True)
        pedm.save(self.model)
        return pedm


def _fault_row(detector, stored: dict) -> dict:
    if stored["data"] is None:
        return {"episodes": 0, "detected": None, "median_delay": None, "pre_onset": None, "auroc": None}
    return cell_row(detector, stored["data"])


def pair_job(config_json: str, out: str, env: str, policy: str, detectors: list[str],
             faults: list[str] | None = None, verbose: bool = False) -> dict:
    """Collect, fit and measure one (env, policy) for ``detectors`` on ``faults`` (default: the config's);
    returns ``{"env", "policy", "computed": [detector names measured now], "collect_s", "seconds"}`` (and prints
    it as one line when ``verbose``, as soon as the job ends)."""
    config = PanelConfig.from_json(config_json)
    faults = [get_fault(f).name for f in (config.faults if faults is None else faults)]
    factories = {name: get_panel_detector(name) for name in detectors}
    started = time.time()
    pair = _Pair(config, out, env, policy)
    for condition, count in zip(NOMINAL, (config.train, config.calibration, config.held_out)):
        pair.collect(condition, count)
    train = pair.load("nominal-train")["data"]
    obs_std = pair.observation_std()
    for fault in faults:
        pair.collect(fault, config.per_fault, obs_std)
    collected = time.time()
    halves, computed = split(), []
    for name, factory in factories.items():
        path = pair.results / f"{slug(name)}.json"
        result = json.loads(path.read_text()) if path.exists() else None
        missing = [f for f in faults if result is None or f not in result["faults"]]
        if not missing:
            continue
        detector_started = time.time()
        calibration = pair.load("nominal-cal")["data"]
        std, thr = split_calibration(calibration, config.rate, seed=config.seed)
        detector = factory(DetectorInputs(pair.pedm(train), train, calibration, std, thr, config.rate, config.seed))
        if result is None:
            result = {"env": env, "policy": policy, "detector": name, "nominal": false_alarm_row(
                detector, pair.load("nominal-test")["data"]), "faults": {}}
        for fault in missing:
            stored = pair.load(fault)
            result["faults"][fault] = {**_fault_row(detector, stored), "half": halves[env, fault],
                                       "ended_before_onset": stored["ended_before_onset"]}
        result["seconds"] = round(result.get("seconds", 0) + time.time() - detector_started, 1)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=1) + "\n")
        computed.append(name)
    summary = {"env": env, "policy": policy, "computed": computed, "collect_s": round(collected - started, 1),
               "seconds": round(time.time() - started, 1)}
    if verbose:
        print(f"{env}/{policy}: measured {', '.join(computed) or 'nothing (stored)'} in {summary['seconds']} s "
              f"(episodes {summary['collect_s']} s)", flush=True)
    return summary


def result_rows(out: str, env: str, policy: str, detectors: list[str]) -> list[dict]:
    """The stored rows of one (env, policy): per detector a ``cell="nominal"`` row (held-out false alarms) and
    one row per measured fault (``cell`` = the fault)."""
    rows = []
    for name in detectors:
        path = Path(out) / "results" / env / policy / f"{slug(name)}.json"
        if not path.exists():
            continue
        result = json.loads(path.read_text())
        key = {"env": env, "policy": policy, "detector": name}
        rows.append({**key, "cell": "nominal", **result["nominal"], "seconds": result.get("seconds")})
        rows += [{**key, "cell": fault, **row} for fault, row in result["faults"].items()]
    return rows
