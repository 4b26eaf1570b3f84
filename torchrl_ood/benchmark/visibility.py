"""The visibility oracle on a stored benchmark run: per task and condition, how much the fault changes the next state.

For each scenario cell of a run (the Fig. 4 force sweep left out), the first ``episodes`` env seeds of the cell are
rolled again with :func:`~torchrl_ood.oracle.oracle_rollout` in the env the run collected them in (the same seed,
so the same onset), with the run's policy: with a deterministic policy (the shipped TD3 actors) that is the stored
episode step for step. A step's scaled effect is ``max_d |effect_d| / sigma_d`` with ``sigma_d`` the run's PEDM
residual standard deviation per observation dimension on the run's nominal test episodes
(:func:`~torchrl_ood.oracle.residual_spread`), as on the generalisation panel
(:mod:`torchrl_ood.benchmark.panel_visibility`, whose rule says when a cell is visible). Cached per task in
``OUT/visibility/TASK.json``; a rerun computes the missing conditions only. The export adds the rows to the task's
record (``"kind": "visibility"``) and the calibrated-alarm table shows them beside the alarms.

Example:
    >>> import tempfile
    >>> from torchrl_ood.benchmark import BenchmarkConfig, run_benchmark
    >>> cfg = BenchmarkConfig(tasks=["cartpole"], scenarios=["force"], severities=["severe"], episodes=2,
    ...                       nominal_episodes=3, policy="random", detectors=["PEDM"],
    ...                       pedm={"hidden": [16], "max_epochs": 1, "particles": 8})
    >>> root = tempfile.mkdtemp()
    >>> _ = run_benchmark(cfg, root, progress=False)
    >>> record = run_visibility(root, "cartpole", episodes=1)
    >>> row = record["conditions"]["force-severe"]
    >>> row["pre_onset_max"], row["reached_onset"], sorted(row)[:3]
    (0.0, 1, ['per_episode', 'pre_onset_max', 'reached_onset'])
"""
from __future__ import annotations

import json
import time

import torch

from torchrl_ood.benchmark.config import BenchmarkConfig
from torchrl_ood.benchmark.episodes import NOMINAL_TEST, _env_for
from torchrl_ood.benchmark.panel_visibility import EPISODES, REDUCE, RULE, visibility_summary
from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.envs import get_task
from torchrl_ood.oracle import nominal_copy, oracle_rollout, residual_spread
from torchrl_ood.trainers.loader import resolve_policy

UNIT = "the run's PEDM residual std per observation dimension on its nominal test episodes"


def run_visibility(root: str, task: str, episodes: int = EPISODES, verbose: bool = False) -> dict:
    """The visibility of every scenario cell of ``task`` in the stored run at ``root``, cached and resumable.

    Needs the run's PEDM fit and nominal test episodes; a cache of another ``episodes`` count raises
    ``ValueError``. Returns ``{"task", "episodes", "reduce", "unit", "rule", "conditions": {condition:
    {"visibility", "scaled_effect", "pre_onset_max", "seeds", "per_episode", "reached_onset", "seconds"}}}``.
    """
    store = RunStore(root)
    config = BenchmarkConfig.from_json(json.dumps(store.read_json("config.json")))
    relative = f"visibility/{task}.json"
    record = store.read_json(relative) or {"task": task, "episodes": episodes, "reduce": REDUCE, "unit": UNIT,
                                           "rule": RULE, "conditions": {}}
    if record["episodes"] != episodes:
        raise ValueError(f"{store.root / relative} holds the visibility of {record['episodes']} episodes per "
                         f"condition, asked {episodes}")
    cells = [c for c in config.scenario_cells(task) if c.magnitude is None and c.key not in record["conditions"]]
    if not cells:
        return record
    model = store.model_path(task, "PEDM")
    if not model.exists():
        raise ValueError(f"no PEDM fit at {model}: run the benchmark with the PEDM detector on {task} first")
    nominal, _ = store.read_episodes(task, NOMINAL_TEST)
    spread = residual_spread(OODDetector.load(model), nominal)
    policy, _ = resolve_policy(task, config.policy)
    horizon = get_task(task).horizon
    for cell in cells:
        started = time.time()
        _, seeds = store.read_episodes(task, cell.key)
        runs = []
        for seed in seeds[:episodes]:
            env = _env_for(config, task, cell.key, seed)
            with torch.no_grad():
                runs.append(oracle_rollout(env, policy, horizon, nominal=nominal_copy(env)))
            env.close()
        record["conditions"][cell.key] = {**visibility_summary(runs, spread, seeds[:episodes]),
                                          "seconds": round(time.time() - started, 1)}
        store.write_json(relative, record)
        if verbose:
            print(f"{task} {cell.key}: visibility {record['conditions'][cell.key]['visibility']} "
                  f"({record['conditions'][cell.key]['seconds']} s)", flush=True)
    return record


def visibility_rows(store: RunStore, task: str) -> list[dict]:
    """The cached visibility of ``task`` as record rows (``"kind": "visibility"``), none if not computed."""
    record = store.read_json(f"visibility/{task}.json")
    if record is None:
        return []
    config = BenchmarkConfig.from_json(json.dumps(store.read_json("config.json")))
    cells = {c.key: c for c in config.scenario_cells(task)}
    return [{"kind": "visibility", "task": task, "detector": "oracle", "condition": key,
             "scenario": cells[key].scenario, "severity": cells[key].severity, "magnitude": None,
             "episodes": record["episodes"],
             **{k: row[k] for k in ("visibility", "scaled_effect", "pre_onset_max", "reached_onset")}}
            for key, row in record["conditions"].items() if key in cells]
