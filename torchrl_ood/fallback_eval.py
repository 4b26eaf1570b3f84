"""``torchrl-ood fallback-eval``: what a fallback buys, per task and severe perturbation, with the shipped policies.

For each task with a shipped policy: collect nominal episodes, fit PEDM (the task's architecture) on all but the
last ``validation`` episodes and calibrate its threshold on those; then, on fresh seeds,

- **nominal**: episodes of the nominal env, unmonitored and monitored with each fallback: the return, the flag
  rate (false alarms) and the fallback's activation rate on nominal episodes;
- **each severe scenario** (perturbation injected at a random step, the paper's protocol): episodes unmonitored
  (shadow mode: the detector scores, the policy keeps control, giving AUROC and the flag rate after onset) and
  monitored with each fallback (same env seeds, so the same onsets): the return and the fallback's activation rate.

Writes a Markdown table (``--out``, default ``docs/fallback-results.md``) and the config plus every figure as JSON
next to it.

Example:
    $ torchrl-ood fallback-eval --tasks cartpole dm-cartpole --fallbacks neutral hold damping --mode latch
"""
from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import torch

from torchrl_ood.envs import get_task, list_scenarios, make_env
from torchrl_ood.evaluation import collect_episodes, run_episode, split_episodes
from torchrl_ood.fallback import FALLBACKS, make_fallback, protect
from torchrl_ood.hooks import summarize

DEFAULT_OUT = "docs/fallback-results.md"


def _episodes(task, scenario, detector, policy, fallback, mode, n, m, episodes, seed):
    if fallback is not None:
        name, kwargs = fallback
        fallback = lambda env: make_fallback(name, env, **kwargs)  # noqa: E731
    env, guarded = protect(make_env(task, scenario, "severe", seed=seed), detector, policy, fallback, mode, n=n, m=m)
    with torch.no_grad():
        return summarize([run_episode(env, guarded, get_task(task).horizon) for _ in range(episodes)])


def evaluate_task(task: str, fallbacks=FALLBACKS, mode: str = "latch", n: int = 1, m: int = 1, episodes: int = 15,
                  validation: int = 2, test_episodes: int = 5, max_epochs: int = 40, rule: str = "max",
                  scenarios=None, seed: int = 0, damping_gain: float = 0.1) -> dict:
    """Fit PEDM for ``task`` and measure every condition (see the module docstring); one dict per table row."""
    from torchrl_ood.detectors.pedm import PEDM
    from torchrl_ood.trainers import load_policy

    started = time.perf_counter()
    torch.manual_seed(seed)
    policy = load_policy(task)
    nominal = collect_episodes(make_env(task, seed=seed), policy, episodes)
    train, val = split_episodes(nominal, validation)
    detector = PEDM.fit(train, seed=seed, max_epochs=max_epochs, progress=False, **get_task(task).pedm_kwargs())
    detector.calibrate(val, rule=rule)
    fit_s = time.perf_counter() - started
    scenarios = scenarios or [s.scenario for s in list_scenarios(task, severity="severe")]
    rows = []
    for i, scenario in enumerate([None, *scenarios]):
        env_seed = seed + 1 + i
        shadow = _episodes(task, scenario, detector, policy, None, mode, n, m, test_episodes, env_seed)
        row = {"scenario": scenario or "nominal", "auroc": shadow["auroc"], "flag_rate": shadow["flag_rate"],
               "false_alarm_rate": shadow["false_alarm_rate"], "return_unmonitored": shadow["return"],
               "fallback": {}}
        for name in fallbacks:
            kwargs = {"gain": damping_gain} if name == "damping" else {}
            s = _episodes(task, scenario, detector, policy, (name, kwargs), mode, n, m, test_episodes, env_seed)
            row["fallback"][name] = {"return": s["return"], "activation_rate": s["fallback_rate"],
                                     "episode_length": s["episode_length"]}
        rows.append(row)
        print(f"  {task} {row['scenario']}: " + format_row(row, fallbacks, rows[0]["return_unmonitored"]), flush=True)
    return {"task": task, "env_id": get_task(task).env_id, "horizon": get_task(task).horizon,
            "nominal_transitions": nominal.numel(), "threshold": detector.threshold_, "fit_s": round(fit_s, 1),
            "wall_s": round(time.perf_counter() - started, 1), "rows": rows}


def _pct(x: float) -> str:
    return "–" if x != x else f"{100 * x:.0f}%"


def format_row(row: dict, fallbacks, nominal_return: float) -> str:
    cells = [row["scenario"], "–" if row["auroc"] != row["auroc"] else f"{row['auroc']:.2f}",
             _pct(row["flag_rate"]), _pct(row["false_alarm_rate"]), f"{nominal_return:.0f}",
             f"{row['return_unmonitored']:.0f}"]
    cells += [f"{row['fallback'][f]['return']:.0f} ({_pct(row['fallback'][f]['activation_rate'])})" for f in fallbacks]
    return "| " + " | ".join(cells) + " |"


def format_report(results: list[dict], config: dict, wall_s: float, command: str) -> str:
    fallbacks = config["fallbacks"]
    mode = config["mode"] + (f" (n={config['n']}, m={config['m']})" if config["mode"] == "hysteresis" else "")
    lines = [
        "# Fallback results",
        "",
        f"Produced by `{command}` in {wall_s / 60:.1f} min ({config['machine']}, torch threads "
        f"{config['threads']}). Config and every figure: `{Path(config['json']).name}`.",
        "",
        f"Per task: PEDM (the task's paper architecture, max {config['max_epochs']} epochs) fitted on "
        f"{config['episodes'] - config['validation']} nominal episodes of the shipped TD3 policy, threshold "
        f"`{config['rule']}` over {config['validation']} held-out episodes; then {config['test_episodes']} "
        "episodes per row on fresh seeds, the perturbation injected at a uniformly drawn step (the paper's "
        f"protocol). Fallback mode: {mode}; damping gain {config['damping_gain']}. Episodes of one row share env seeds (so onsets) across columns.",
        "",
        "Columns: **AUROC** and **flags after onset** from the unmonitored (shadow) episodes; **false alarms**: share "
        "of pre-onset (nominal row: all) steps flagged; **nominal**: the task's nominal return, unmonitored; "
        "**unmonitored**: the return of this row's episodes with the policy always in control; one column per "
        "fallback: return with the fallback guard, and in brackets the share of steps on the fallback. The "
        "nominal row's brackets are the fallback's activation rate on nominal episodes.",
        "",
    ]
    for res in results:
        lines += [f"## {res['task']} ({res['env_id']}, horizon {res['horizon']})", "",
                  f"Threshold {res['threshold']:.4g} from {res['nominal_transitions']} nominal transitions; "
                  f"{res['wall_s'] / 60:.1f} min for the task.", "",
                  "| " + " | ".join(["scenario", "AUROC", "flags after onset", "false alarms", "nominal",
                                     "unmonitored", *[f"{f} fallback" for f in fallbacks]]) + " |",
                  "|" + "---|" * (6 + len(fallbacks))]
        nominal_return = res["rows"][0]["return_unmonitored"]
        lines += [format_row(r, fallbacks, nominal_return) for r in res["rows"]]
        lines.append("")
    return "\n".join(lines)


def run(tasks=None, fallbacks=FALLBACKS, mode="latch", n=1, m=1, episodes=15, validation=2, test_episodes=5,
        max_epochs=40, rule="max", scenarios=None, seed=0, threads=1, out=DEFAULT_OUT, damping_gain=0.1,
        command="torchrl-ood fallback-eval") -> list[dict]:
    """Run :func:`evaluate_task` for ``tasks`` (default: every task with a shipped policy) and write the report."""
    from torchrl_ood.trainers import shipped_tasks

    torch.set_num_threads(threads)
    shipped = shipped_tasks()
    tasks = list(tasks or shipped)
    for task in tasks:
        get_task(task)
    missing = [t for t in tasks if t not in shipped]
    if missing:
        print(f"skipping {missing}: no shipped policy (shipped: {shipped})")
    tasks = [t for t in tasks if t in shipped]
    if not tasks:
        raise SystemExit("fallback-eval: none of the tasks has a shipped policy")
    json_path = str(Path(out).with_suffix(".json"))
    config = dict(tasks=tasks, fallbacks=list(fallbacks), mode=mode, n=n, m=m, episodes=episodes,
                  validation=validation, test_episodes=test_episodes, max_epochs=max_epochs, rule=rule,
                  scenarios=scenarios, seed=seed, threads=threads, damping_gain=damping_gain, json=json_path,
                  machine=f"{platform.machine()} CPU, no GPU",
                  torch=torch.__version__)
    started = time.perf_counter()
    results = [evaluate_task(t, fallbacks, mode, n, m, episodes, validation, test_episodes, max_epochs, rule,
                             scenarios, seed, damping_gain) for t in tasks]
    wall = time.perf_counter() - started
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(format_report(results, config, wall, command) + "\n")
    Path(json_path).write_text(json.dumps({"config": config, "command": command, "wall_s": round(wall, 1),
                                           "results": results}, indent=2) + "\n")
    print(f"wrote {out} and {json_path} in {wall / 60:.1f} min")
    return results


def _cli(args) -> int:
    import shlex
    import sys

    command = "torchrl-ood " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["fallback-eval"] \
        else "torchrl-ood fallback-eval"
    run(args.tasks, args.fallbacks, args.mode, args.n, args.m, args.episodes, args.validation, args.test_episodes,
        args.max_epochs, args.rule, args.scenarios, args.seed, args.threads, args.out, args.damping_gain, command)
    return 0


def register_cli(subparsers) -> None:
    """Add ``fallback-eval`` to the ``torchrl-ood`` command line.

    Example:
        $ torchrl-ood fallback-eval --tasks cartpole --test-episodes 5
    """
    p = subparsers.add_parser("fallback-eval", help="returns with and without a fallback under severe perturbations")
    p.add_argument("--tasks", nargs="+", default=None, help="suite tasks (default: every task with a shipped policy)")
    p.add_argument("--fallbacks", nargs="+", default=list(FALLBACKS), choices=list(FALLBACKS))
    p.add_argument("--mode", default="latch", choices=["immediate", "latch", "hysteresis"])
    p.add_argument("--n", type=int, default=1, help="hysteresis: consecutive flags before switching")
    p.add_argument("--m", type=int, default=1, help="hysteresis: consecutive clear steps before switching back")
    p.add_argument("--episodes", type=int, default=15, help="nominal episodes for fitting and calibration")
    p.add_argument("--validation", type=int, default=2, help="of those, held out to calibrate the threshold")
    p.add_argument("--test-episodes", type=int, default=5, help="episodes per row and condition")
    p.add_argument("--max-epochs", type=int, default=40)
    p.add_argument("--rule", default="max", help="threshold rule: mean, max, k_max, quantile")
    p.add_argument("--scenarios", nargs="+", default=None, help="default: every severe scenario of the task")
    p.add_argument("--damping-gain", type=float, default=0.1, help="gain of the damping fallback")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=DEFAULT_OUT, help="Markdown table; the JSON goes next to it")
    p.set_defaults(func=_cli)
