"""The main job: fit the monitor on nominal episodes of the shipped policy and watch episodes perturbed mid-episode.

``torchrl-ood demo`` (defaults: HalfCheetah-v5, the shipped TD3 policy) collects nominal episodes to train PEDM,
others to calibrate and others held out, fits :func:`torchrl_ood.fit_monitor` at a per-episode false-alarm budget
(default 5 %), then runs episodes of each severe scenario with the perturbation injected at a random step, and
prints per scenario: the share of episodes detected (first alarm at or after the onset), the median delay, the
held-out nominal false alarms, the share of perturbed episodes alarmed before the onset, then AUROC.

Example:
    $ torchrl-ood demo --task halfcheetah --episodes 20 --test-episodes 5
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from torchrl_ood.detectors.episodic import required_episodes
from torchrl_ood.envs import make_env
from torchrl_ood.evaluation import collect_episodes, detection_metrics, monitored_episodes
from torchrl_ood.monitor import MIN_STANDARDISATION_EPISODES, fit_monitor

DEFAULT_SCENARIOS = ("action_offset", "action_factor", "action_noise", "force", "body_mass")


def resolve_policy(task: str, policy: str):
    """``"shipped"`` (the task's shipped TD3 actor), ``"random"`` (uniform actions) or a path to a policy file."""
    if policy == "random":
        return None, "random actions"
    from torchrl_ood.trainers import load_policy, shipped_tasks

    if policy == "shipped":
        if task not in shipped_tasks():
            print(f"note: no shipped policy for {task!r} yet (shipped: {shipped_tasks()}); using random actions")
            return None, "random actions"
        return load_policy(task), f"shipped TD3 policy for {task}"
    return load_policy(path=policy, env=make_env(task)), f"policy file {policy}"


def run_demo(task: str = "halfcheetah", episodes: int = 20, test_episodes: int = 5, scenarios=DEFAULT_SCENARIOS,
             severity: str = "severe", false_alarm_rate: float = 0.05, policy: str = "shipped", seed: int = 0,
             max_epochs: int = 60, out: str | None = None) -> list[dict]:
    """Run the demo and return one row of metrics per scenario (see the module docstring).

    ``episodes`` nominal episodes train PEDM; as many as the budget needs (``required_episodes`` + the
    standardisation ones, at least ``episodes``) calibrate; ``episodes`` more are held out for the false alarms.
    """
    torch.manual_seed(seed)
    actor, policy_name = resolve_policy(task, policy)
    started = time.perf_counter()
    n_calibration = max(episodes, required_episodes(false_alarm_rate) + MIN_STANDARDISATION_EPISODES)
    train, calibration, held_out = (collect_episodes(make_env(task, seed=seed + k), actor, n)
                                    for k, n in ((0, episodes), (1000, n_calibration), (2000, episodes)))
    print(f"{task}: {policy_name}; nominal episodes: {episodes} train, {n_calibration} calibrate, {episodes} "
          f"held out; return {train['next', 'reward'].sum().item() / episodes:.1f} per episode")
    monitor = fit_monitor(train, calibration, false_alarm_rate, task=task, seed=seed, max_epochs=max_epochs)
    false_alarms = monitor.false_alarm_rate(held_out)
    print(f"monitor fitted in {time.perf_counter() - started:.0f} s; budget {false_alarm_rate:.0%} of nominal "
          f"episodes; held-out nominal episodes alarmed: {false_alarms:.0%} of {episodes}")
    rows = []
    for i, scenario in enumerate(scenarios):
        runs = monitored_episodes(task, scenario, severity, monitor, actor, test_episodes, seed=seed + 1 + i)
        rows.append({"scenario": scenario, "severity": severity, "nominal_false_alarms": false_alarms,
                     **detection_metrics(runs)})
    print(format_table(rows))
    print(f"total wall time {time.perf_counter() - started:.0f} s")
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        config = dict(task=task, episodes=episodes, test_episodes=test_episodes, scenarios=list(scenarios),
                      severity=severity, false_alarm_rate=false_alarm_rate, policy=policy, seed=seed,
                      max_epochs=max_epochs)
        Path(out).write_text(json.dumps({"config": config, "rows": rows}, indent=2))
    return rows


def format_table(rows: list[dict]) -> str:
    cols = [("scenario", "scenario", "{}"), ("detected_share", "detected", "{:.0%}"),
            ("median_delay", "median delay", "{:.0f}"), ("nominal_false_alarms", "held-out false alarms", "{:.0%}"),
            ("false_alarm_episodes", "alarmed before onset", "{:.0%}"), ("auroc", "AUROC", "{:.3f}"),
            ("return", "return", "{:.0f}")]
    lines = [" | ".join(h for _, h, _ in cols), " | ".join("---" for _ in cols)]
    for row in rows:
        lines.append(" | ".join(fmt.format(row[k]) for k, _, fmt in cols))
    return "\n".join(lines)


def _cli(args) -> int:
    torch.set_num_threads(args.threads)
    run_demo(args.task, args.episodes, args.test_episodes, args.scenarios, args.severity, args.false_alarm_rate,
             args.policy, args.seed, args.max_epochs, args.out)
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("demo", help="fit the monitor on nominal episodes and watch perturbed ones")
    p.add_argument("--task", default="halfcheetah")
    p.add_argument("--episodes", type=int, default=20, help="nominal episodes to train on (and to hold out)")
    p.add_argument("--test-episodes", type=int, default=5, help="perturbed episodes per scenario")
    p.add_argument("--scenarios", nargs="+", default=list(DEFAULT_SCENARIOS))
    p.add_argument("--severity", default="severe", choices=["minor", "severe"])
    p.add_argument("--false-alarm-rate", type=float, default=0.05, help="per-episode budget on nominal episodes")
    p.add_argument("--policy", default="shipped", help="'shipped', 'random' or a policy file")
    p.add_argument("--max-epochs", type=int, default=60)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=None, help="write the config and rows as JSON here")
    p.set_defaults(func=_cli)
