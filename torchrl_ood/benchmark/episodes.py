"""Collect the protocol's episodes once and store them, so every detector is scored on the same transitions.

Per task: ``nominal_episodes`` nominal episodes to fit on (``"nominal-fit"``), ``calibration_episodes`` nominal
episodes the calibrated alarms standardise and set their threshold on (``"nominal-cal"``, when asked for),
``episodes`` fully nominal test episodes (``"nominal"``: false alarms, nominal return) and ``episodes`` episodes
of every scenario cell, each
with its own env seed (:meth:`BenchmarkConfig.episode_seed`) and, in perturbed cells, the suite's random
injection step in ``[2, horizon)`` drawn from that seed. Episodes run with the monitored policy alone; detectors
score the stored transitions afterwards.

Example:
    >>> import tempfile
    >>> from torchrl_ood.benchmark.config import BenchmarkConfig
    >>> from torchrl_ood.benchmark.store import RunStore
    >>> cfg = BenchmarkConfig(tasks=["cartpole"], scenarios=["force"], severities=["severe"], episodes=2,
    ...                       nominal_episodes=3, policy="random")
    >>> store = RunStore(tempfile.mkdtemp())
    >>> collect_condition(cfg, store, "cartpole", "force-severe")
    'force-severe'
    >>> data, seeds = store.read_episodes("cartpole", "force-severe")
    >>> data["collector", "traj_ids"].unique().tolist(), len(seeds)
    ([0, 1], 2)
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_ood.benchmark.config import BenchmarkConfig
from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.envs import get_task, make_env
from torchrl_ood.evaluation import run_episodes_batched
from torchrl_ood.trainers.loader import policy_sha256, resolve_policy
from torchrl_ood.transforms.perturbations import InjectionSchedule

NOMINAL_FIT, NOMINAL_CAL, NOMINAL_TEST = "nominal-fit", "nominal-cal", "nominal"
_COUNTS = {NOMINAL_FIT: "nominal_episodes", NOMINAL_CAL: "calibration_episodes"}
_KEEP = ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
         ("next", "ood_label"), ("collector", "traj_ids"))


def conditions(config: BenchmarkConfig, task: str) -> list[str]:
    """Every condition of ``task`` whose episodes the run needs, nominal ones first."""
    calibration = [NOMINAL_CAL] if config.calibration_episodes else []
    return [NOMINAL_FIT, *calibration, NOMINAL_TEST] + [cell.key for cell in config.scenario_cells(task)]


def condition_episodes(config: BenchmarkConfig, condition: str) -> int:
    """How many episodes ``condition`` has in a run of ``config``.

    Example:
        >>> config = BenchmarkConfig(tasks=["cartpole"], episodes=100, nominal_episodes=50, calibration_episodes=40)
        >>> [condition_episodes(config, c) for c in ("nominal-fit", "nominal-cal", "nominal", "force-severe")]
        [50, 40, 100, 100]
    """
    return getattr(config, _COUNTS[condition]) if condition in _COUNTS else config.episodes


def _env_for(config: BenchmarkConfig, task: str, condition: str, seed: int):
    if condition in (NOMINAL_FIT, NOMINAL_CAL, NOMINAL_TEST):
        return make_env(task, seed=seed)
    cell = {c.key: c for c in config.scenario_cells(task)}[condition]
    injection = None
    if cell.magnitude is not None:
        injection = InjectionSchedule(low=2, horizon=get_task(task).horizon, magnitude=cell.magnitude, seed=seed)
    return make_env(task, cell.scenario, cell.severity, seed=seed, injection=injection)


def collect_episodes_for(config: BenchmarkConfig, task: str, condition: str, policy) -> tuple[TensorDictBase, list]:
    """The episodes of one condition as a flat batch with ``("collector", "traj_ids")``, and their env seeds.

    Episodes run ``config.collect_batch`` at a time as sub-envs of one ``SerialEnv`` (one policy call per step),
    each with its own seed and injection schedule. Nominal episodes get an all-False ``("next", "ood_label")``, so
    every stored batch has the same keys.
    """
    count = condition_episodes(config, condition)
    horizon = get_task(task).horizon
    seeds = [config.episode_seed(task, condition, index) for index in range(count)]
    runs = []
    for start in range(0, count, config.collect_batch):
        chunk = seeds[start:start + config.collect_batch]
        torch.manual_seed(chunk[0])  # random actions (policy None) draw from torch's global generator
        kwargs = [dict(config=config, task=task, condition=condition, seed=seed) for seed in chunk]
        episodes = run_episodes_batched(_env_for, kwargs, policy, horizon)
        for index, episode in enumerate(episodes, start):
            if ("next", "ood_label") not in episode.keys(True):
                episode.set(("next", "ood_label"), torch.zeros(*episode.batch_size, 1, dtype=torch.bool))
            episode.set(("collector", "traj_ids"), torch.full(episode.batch_size, index, dtype=torch.long))
            runs.append(episode.select(*_KEEP))
    return torch.cat(runs), seeds


def policy_fingerprint(task: str, policy: str) -> str:
    """``"random"``, or the SHA-256 of the policy file (the shipped one for ``"shipped"``), to record with results.

    Example:
        >>> policy_fingerprint("cartpole", "random")
        'random'
    """
    if policy == "random":
        return "random"
    return policy_sha256(task) if policy == "shipped" else policy_sha256(path=policy)


def collect_condition(config: BenchmarkConfig, store: RunStore, task: str, condition: str) -> str:
    """Collect and store one condition's episodes unless the store has them; returns the condition.

    The fingerprint of the policy that ran goes to ``OUT/episodes/TASK/CONDITION.policy.json``.
    """
    if not store.has_episodes(task, condition):
        fingerprint = policy_fingerprint(task, config.policy)
        policy, _ = resolve_policy(task, config.policy)
        data, seeds = collect_episodes_for(config, task, condition, policy)
        store.write_json(f"episodes/{task}/{condition}.policy.json", {"policy": config.policy, "sha256": fingerprint})
        store.write_episodes(task, condition, data, seeds)
    return condition
