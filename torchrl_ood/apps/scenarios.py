"""``torchrl-ood scenarios``: list every (task, scenario, severity) of the suite with its parameters.

``--deviation`` also runs each scenario and prints how far it moves the trajectory (:func:`trajectory_deviation`).

Example:
    $ torchrl-ood scenarios --task halfcheetah --severity severe
    $ torchrl-ood scenarios --markdown
"""
from __future__ import annotations

import json

import torch

from torchrl_ood.envs import make_env
from torchrl_ood.envs.scenarios import SEVERITIES, Scenario, format_parameters, list_scenarios, scenarios_markdown


def trajectory_deviation(scenario: Scenario, steps: int = 50, seed: int = 0) -> float:
    """How much a scenario moves the trajectory: max |obs - nominal obs| over ``steps`` steps (or until either
    episode ends), perturbed from the first step, same seed and same fixed actions (uniform in ±0.3, seeded).

    Example:
        >>> from torchrl_ood.envs import get_scenario
        >>> trajectory_deviation(get_scenario("halfcheetah", "force", "severe"))  # doctest: +SKIP
        1.23...
    """
    def replay(actions):
        step = iter(range(len(actions)))
        return lambda td: td.set("action", actions[next(step)].clone())

    nominal = make_env(scenario.task, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    actions = (torch.rand(steps, nominal.action_spec.shape[-1], generator=g) * 2 - 1) * 0.3
    ref = nominal.rollout(steps, replay(actions))["next", "observation"]
    env = make_env(scenario.task, scenario.scenario, scenario.severity, seed=seed, injection=0)
    obs = env.rollout(steps, replay(actions))["next", "observation"]
    n = min(len(ref), len(obs))
    return (obs[:n] - ref[:n]).abs().max().item()


def _cli(args) -> int:
    torch.set_num_threads(1)
    if args.markdown:
        print(scenarios_markdown())
        return 0
    rows = list_scenarios(args.task, args.scenario, args.severity)
    deviations = [f"{trajectory_deviation(s):.3g}" for s in rows] if args.deviation else None
    if args.json:
        records = [{"task": s.task, "scenario": s.scenario, "severity": s.severity, "kind": s.kind,
                    "parameters": s.parameters} for s in rows]
        for r, d in zip(records, deviations or []):
            r["deviation"] = float(d)
        print(json.dumps(records, indent=2))
        return 0
    header = ("task", "scenario", "severity", "kind") + (("deviation",) if deviations else ()) + ("parameters",)
    table = [header] + [
        (s.task, s.scenario, s.severity, s.kind) + ((deviations[i],) if deviations else ())
        + (format_parameters(s.parameters),)
        for i, s in enumerate(rows)
    ]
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
    p.add_argument("--markdown", action="store_true", help="print the whole catalogue as a markdown table")
    p.add_argument("--deviation", action="store_true",
                   help="also run each scenario (perturbed from step 0, 50 fixed actions) and print the largest "
                        "observation deviation from the nominal trajectory")
    p.set_defaults(func=_cli)
