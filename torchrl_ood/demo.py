"""The main job: fit PEDM on nominal episodes of the shipped policy and monitor episodes perturbed mid-episode.

``torchrl-ood demo`` (defaults: HalfCheetah-v5, the shipped TD3 policy) collects nominal episodes, fits PEDM on
90 % of them, calibrates its threshold on the rest, then runs episodes of each severe scenario with the
perturbation injected at a random step, and prints AUROC, AP and the alarm statistics at the calibrated
threshold.

Example:
    $ torchrl-ood demo --task halfcheetah --episodes 20 --test-episodes 5
"""
from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import torch

from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.envs import SCENARIOS, TASKS, get_task, list_scenarios, make_env
from torchrl_ood.evaluation import collect_episodes, detection_metrics, monitored_episodes, split_episodes
from torchrl_ood.thresholds import RULES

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
             severity: str = "severe", rule: str = "max", policy: str = "shipped", seed: int = 0,
             max_epochs: int = 60, out: str | None = None) -> list[dict]:
    """Run the demo and return one row of metrics per scenario (see the module docstring)."""
    torch.manual_seed(seed)
    actor, policy_name = resolve_policy(task, policy)
    started = time.perf_counter()
    nominal = collect_episodes(make_env(task, seed=seed), actor, episodes)
    train, validation = split_episodes(nominal, max(1, episodes // 10))
    print(f"{task}: {policy_name}; {episodes} nominal episodes ({nominal.numel()} transitions), "
          f"return {nominal['next', 'reward'].sum().item() / episodes:.1f} per episode")
    detector = PEDM.fit(train, seed=seed, max_epochs=max_epochs, **get_task(task).pedm_kwargs())
    detector.calibrate(validation, rule=rule)
    print(f"PEDM fitted in {time.perf_counter() - started:.0f} s; threshold ({rule}) = {detector.threshold_:.4g}")
    rows = []
    for i, scenario in enumerate(scenarios):
        runs = monitored_episodes(task, scenario, severity, detector, actor, test_episodes, seed=seed + 1 + i)
        rows.append({"scenario": scenario, "severity": severity, **detection_metrics(runs)})
    print(format_table(rows))
    print(f"total wall time {time.perf_counter() - started:.0f} s")
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        config = dict(task=task, episodes=episodes, test_episodes=test_episodes, scenarios=list(scenarios),
                      severity=severity, rule=rule, policy=policy, seed=seed, max_epochs=max_epochs)
        Path(out).write_text(json.dumps({"config": config, "rows": rows}, indent=2))
    return rows


def format_table(rows: list[dict]) -> str:
    cols = [("scenario", "scenario", "{}"), ("auroc", "AUROC", "{:.3f}"), ("ap", "AP", "{:.3f}"),
            ("flag_rate_before", "flags before", "{:.1%}"), ("flag_rate_after", "flags after", "{:.1%}"),
            ("detected_share", "detected", "{:.0%}"), ("median_delay", "median delay", "{:.0f}"),
            ("return", "return", "{:.0f}")]
    lines = [" | ".join(h for _, h, _ in cols), " | ".join("---" for _ in cols)]
    for row in rows:
        lines.append(" | ".join(fmt.format(row[k]) for k, _, fmt in cols))
    return "\n".join(lines)


def _cli(parser: argparse.ArgumentParser, args) -> int:
    available = {s.scenario for s in list_scenarios(args.task, severity=args.severity)}
    missing = [s for s in args.scenarios if s not in available]
    if missing:
        parser.error(f"task {args.task!r} has no {args.severity} scenario {', '.join(missing)}; "
                     f"it has: {', '.join(sorted(available))}")
    torch.set_num_threads(args.threads)
    run_demo(args.task, args.episodes, args.test_episodes, args.scenarios, args.severity, args.rule, args.policy,
             args.seed, args.max_epochs, args.out)
    return 0


def _at_least(minimum: int):
    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    parse.__name__ = "integer"  # argparse names the type in its error: "invalid integer value"
    return parse


def register_cli(subparsers) -> None:
    """Add ``demo`` (options with help, defaults and choices; bad values are argparse errors, exit status 2)."""
    p = subparsers.add_parser("demo", help="fit PEDM on nominal episodes and monitor perturbed ones",
                              description="Fit PEDM on nominal episodes of a task and monitor perturbed ones.",
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--task", default="halfcheetah", choices=list(TASKS), metavar="TASK",
                   help=f"task of the suite: {', '.join(TASKS)}")
    p.add_argument("--episodes", type=_at_least(3), default=20,
                   help="nominal episodes (90%% fit, 10%% calibrate; at least 3)")
    p.add_argument("--test-episodes", type=_at_least(1), default=5, help="perturbed episodes per scenario")
    names = sorted({key[1] for key in SCENARIOS})
    p.add_argument("--scenarios", nargs="+", default=list(DEFAULT_SCENARIOS), choices=names, metavar="SCENARIO",
                   help=f"perturbation scenarios: {', '.join(names)} (the task must have them)")
    p.add_argument("--severity", default="severe", choices=["minor", "severe"], help="scenario severity")
    p.add_argument("--rule", default="max", choices=RULES, help="threshold rule")
    p.add_argument("--policy", default="shipped", help="'shipped', 'random' or a policy file")
    p.add_argument("--max-epochs", type=_at_least(1), default=60, help="PEDM training epochs at most")
    p.add_argument("--seed", type=int, default=0, help="seeds the envs, the injection draws and PEDM")
    p.add_argument("--threads", type=_at_least(1), default=2, help="torch threads")
    p.add_argument("--out", default=None, help="write the config and rows as JSON here")
    p.set_defaults(func=functools.partial(_cli, p))
