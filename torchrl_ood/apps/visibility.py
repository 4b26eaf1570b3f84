"""``torchrl-ood visibility``: how visible each scenario of a task is from transitions, as the simulator says.

For every scenario of the task (optionally one scenario / severity), ``--episodes`` perturbed episodes of the
task's horizon with the policy (onsets drawn as in the benchmark) are rolled with their nominal counterfactual
(:func:`torchrl_ood.oracle.oracle_rollout`); effects are scaled by a spread measured on ``--nominal-episodes``
nominal episodes of the same policy, ``--unit``: ``step`` (the step change ``s' - s``,
:func:`~torchrl_ood.oracle.step_change_spread`), ``linear`` (the residual of a linear model,
:func:`~torchrl_ood.oracle.linear_residual_spread`) or ``pedm`` (the residual of a PEDM of the task's size fitted
on them, :func:`~torchrl_ood.oracle.residual_spread`). The table gives, per scenario, the
median over episodes of the visibility (share of post-onset steps whose scaled effect exceeds 1) and of the median
post-onset scaled effect; ``pre`` is the largest scaled effect before any onset (0 for a correct oracle).

Example:
    $ torchrl-ood visibility --task reacher --episodes 3
    $ torchrl-ood visibility --task cartpole --episodes 3 --out visibility-cartpole.json
"""
from __future__ import annotations

import json
import math

import torch

from torchrl_ood.envs import get_task, make_env
from torchrl_ood.envs.scenarios import SEVERITIES, list_scenarios
from torchrl_ood.detectors import PEDM
from torchrl_ood.oracle import (
    linear_residual_spread,
    nominal_copy,
    oracle_rollout,
    residual_spread,
    scenario_visibility,
    step_change_spread,
)

UNITS = ("step", "linear", "pedm")
from torchrl_ood.trainers.loader import resolve_policy


def nominal_spread(task: str, policy=None, episodes: int = 3, unit: str = "step", seed: int = 10_000,
                   pedm_epochs: int = 50) -> torch.Tensor:
    """The spread (``unit``: one of :data:`UNITS`) of ``episodes`` nominal episodes of ``task`` with ``policy``.

    Example:
        >>> nominal_spread("cartpole", episodes=2, unit="linear").shape  # random actions
        torch.Size([4])
    """
    if unit not in UNITS:
        raise ValueError(f"unit must be one of {UNITS}, got {unit!r}")
    env = make_env(task, seed=seed)
    with torch.no_grad():
        nominal = [env.rollout(get_task(task).horizon, policy) for _ in range(episodes)]
    if unit == "step":
        return step_change_spread(nominal)
    if unit == "linear":
        return linear_residual_spread(nominal)
    data = torch.cat(nominal)  # episodes end with done: read back apart by episode_ids
    pedm = PEDM.fit(data, **get_task(task).pedm_kwargs(), max_epochs=pedm_epochs, progress=False)
    return residual_spread(pedm, data)


def visibility_table(task: str, policy=None, episodes: int = 3, seed: int = 0, scenario: str | None = None,
                     severity: str | None = None, reduce: str = "max", unit: str = "step",
                     nominal_episodes: int | None = None, pedm_epochs: int = 50) -> dict:
    """The visibility of every (matching) scenario of ``task``: ``{"spread": [...], "rows": [...]}``, one row per
    scenario with ``task, scenario, severity, visibility, scaled_effect, pre_onset_max, episodes``.

    Example:
        >>> out = visibility_table("cartpole", episodes=1, scenario="sensor_shutdown")  # random actions
        >>> [r["scenario"] for r in out["rows"]]
        ['sensor_shutdown']
    """
    horizon = get_task(task).horizon
    spread = nominal_spread(task, policy, nominal_episodes or episodes, unit, seed + 10_000, pedm_epochs)
    rows = []
    for s in list_scenarios(task, scenario, severity):
        env = make_env(task, s.scenario, s.severity, seed=seed)
        copy = nominal_copy(env)
        with torch.no_grad():
            runs = [oracle_rollout(env, policy, horizon, nominal=copy) for _ in range(episodes)]
        rows.append({"task": task, "scenario": s.scenario, "severity": s.severity,
                     **scenario_visibility(runs, spread, reduce)})
    return {"task": task, "episodes": episodes, "nominal_episodes": nominal_episodes or episodes, "seed": seed,
            "reduce": reduce, "unit": unit, **({"pedm_epochs": pedm_epochs} if unit == "pedm" else {}),
            "spread": spread.tolist(), "rows": rows}


def format_table(rows: list[dict]) -> str:
    """The rows as an aligned text table (visibility as a percentage)."""
    def pct(v):
        return "n/a" if math.isnan(v) else f"{100 * v:.0f} %"

    lines = [("task", "scenario", "severity", "visibility", "scaled effect", "pre")]
    lines += [(r["task"], r["scenario"], r["severity"], pct(r["visibility"]), f"{r['scaled_effect']:.3g}",
               f"{r['pre_onset_max']:.2g}") for r in rows]
    widths = [max(len(line[i]) for line in lines) for i in range(len(lines[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(line, widths)).rstrip() for line in lines)


def _cli(args) -> int:
    torch.set_num_threads(1)
    policy, name = resolve_policy(args.task, args.policy)
    out = visibility_table(args.task, policy, args.episodes, args.seed, args.scenario, args.severity, args.reduce,
                           args.unit, args.nominal_episodes, args.pedm_epochs)
    out["policy"] = name
    print(f"# {args.task}, {name}, {args.episodes} episodes per scenario, unit={args.unit}, reduce={args.reduce}")
    print(format_table(out["rows"]))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=2)
    return 0


def register_cli(subparsers) -> None:
    """Add ``torchrl-ood visibility``: the visibility oracle over the scenarios of one task."""
    p = subparsers.add_parser("visibility", help="how visible each scenario of a task is (the visibility oracle)",
                              description=__doc__.splitlines()[0].replace("``", ""))
    p.add_argument("--task", required=True, help="a task of the suite")
    p.add_argument("--episodes", type=int, default=3, help="episodes per scenario (and nominal episodes)")
    p.add_argument("--policy", default="shipped", help="'shipped', 'random' or a policy file")
    p.add_argument("--scenario", help="only this scenario")
    p.add_argument("--severity", choices=SEVERITIES, help="only this severity")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reduce", choices=("max", "rms"), default="max",
                   help="scaled effect over dimensions: the largest one, or the root mean square")
    p.add_argument("--unit", choices=UNITS, default="step",
                   help="the spread effects are scaled by: nominal step change, linear-model or PEDM residual")
    p.add_argument("--nominal-episodes", type=int, help="nominal episodes for the spread (default: --episodes)")
    p.add_argument("--pedm-epochs", type=int, default=50, help="most training epochs of the PEDM of --unit pedm")
    p.add_argument("--out", help="write the table (and the spread) as JSON here")
    p.set_defaults(func=_cli)
