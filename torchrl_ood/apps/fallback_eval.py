"""``torchrl-ood fallback-eval``: what guarded control buys, per task, severe fault and fallback, as result data.

For each task the monitor is :func:`torchrl_ood.fit_monitor`'s calibrated one: a PEDM (the task's architecture)
fitted on nominal *training* episodes of the shipped primary policy, standardised and thresholded on nominal
*calibration* episodes of other env seeds (neither set shares a seed with the evaluation episodes), so that a
nominal episode raises an alarm with probability at most the budget (``--budget``, default 5 % per episode). Then,
per row (nominal and every severe scenario, the fault injected at a step drawn per episode: the paper's
protocol), the same ``episodes`` env seeds (so the same onsets) run under every condition:

- ``primary``: the primary alone, the monitor in shadow mode (its flags and the take-overs it *would* cause);
- ``robust``: the task's robust fallback (``trainers/policies/<task>-robust``, domain-randomised TD3, or a candidate
  file given as ``--robust``) alone;
- ``guarded:<fallback>``: :class:`~torchrl_ood.fallback.FallbackPolicy` handing control from the primary to
  ``robust`` or a stock fallback (``neutral``, ``hold``, ``damping``);
- ``switch:robust``: TorchRL's ``ConditionalPolicySwitch`` (the peer mechanism: a transform that steps the
  robust policy inside ``env.step`` while the monitor flags), driven by the same monitor.

The switching rule (``--mode latch``, the default): the fallback takes over at the step after the monitor's first
alarm and keeps control until the episode ends. The monitor is calibrated on the episode's *first* alarm, so the
budget bounds the share of nominal episodes handed over. (``--mode hysteresis`` hands control back to the primary
after ``--hand-back`` consecutive clear steps, 1 by default; its first take-over is the same.)

The trade-off a user chooses from: the same fitted PEDM recalibrated at each of ``--budgets`` (1, 5, 10, 20 % by
default; ``fit_monitor(None, calibration, budget, base=pedm)``) guards the primary with the robust fallback on every
row (``row["tradeoff"]``, the evaluation budget's episodes being ``guarded:robust``). The calibration set holds
twice the threshold episodes the smallest budget needs, so every budget splits it into the same standardisation
and threshold halves: the monitors differ in their threshold only.

Every episode records its return, env steps, fault onset, first unsafe step (:mod:`torchrl_ood.envs.safety`),
first take-over and number of take-overs; :mod:`torchrl_ood.apps.fallback_report` summarises them (means with
95 % intervals), checks the aims of issue 30 and renders ``docs/fallback-results.md`` from
``docs/data/fallback-results.json``.

Example:
    $ torchrl-ood fallback-eval --tasks cartpole --episodes 20 --budget 0.05
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import sys
import time
from functools import partial
from pathlib import Path

import torch
from torchrl.envs import Compose, ConditionalPolicySwitch, RewardSum, SerialEnv, StepCounter

from torchrl_ood.apps import fallback_report
from torchrl_ood.detectors import ResidualDetector
from torchrl_ood.detectors.episode_calibration import required_episodes
from torchrl_ood.envs import TASKS, get_task, list_scenarios, make_env
from torchrl_ood.envs.safety import UnsafeTracker
from torchrl_ood.evaluation import collect_episodes_batched, rollout_first_episodes
from torchrl_ood.fallback import FALLBACKS, DampingFallback, make_fallback, protect
from torchrl_ood.hooks import summarize
from torchrl_ood.monitor import MIN_STANDARDISATION_EPISODES, fit_monitor
from torchrl_ood.provenance import provenance
from torchrl_ood.trainers.loader import POLICY_DIR, load_policy, policy_sha256, shipped_policies, shipped_tasks
from torchrl_ood.transforms import InjectionSchedule, OODTransform

DATA = Path(__file__).resolve().parents[2] / "docs" / "data" / "fallback-results.json"
ROBUST = "robust"
#: first env seed (after the config seed) of the monitor's nominal training and calibration episodes: apart from
#: the evaluation rows' seeds (config seed + 1000 * (row + 1) + episode).
NOMINAL_SEEDS = {"train": 100_000, "calibration": 200_000}
#: observation entries of the actuated joints' velocities (DampingFallback in batched envs), per task.
VELOCITY_INDEX = {"cartpole": [2], "dm-cartpole": [3], "hopper": [8, 9, 10], "halfcheetah": [11, 12, 13, 14, 15, 16],
                  "pusher": [7, 8, 9, 10, 11, 12, 13], "reacher": [6, 7]}


def robust_stem(task: str) -> str:
    """File stem of the task's robust fallback in ``trainers/policies/``.

    Example:
        >>> robust_stem("cartpole")
        'cartpole-robust'
    """
    return f"{task}-{ROBUST}"


def _env(task: str, scenario: str | None, seed: int):
    """One episode's env: the scenario (fault onset drawn from ``seed``) with return, step and unsafe tracking."""
    env = make_env(task, scenario, "severe", seed=seed)
    return env.append_transform(Compose(RewardSum(), StepCounter(step_count_key="env_steps"), UnsafeTracker(task)))


def onset_of(task: str, scenario: str | None, seed: int) -> int | None:
    """The fault onset (first perturbed step, from 0) of the episode of ``_env(task, scenario, seed)``.

    Example:
        >>> td = make_env("cartpole", "force", seed=3).rollout(200, load_policy("cartpole"))  # balances until the fault
        >>> int(td["next", "ood_label"].flatten().nonzero()[0]) == onset_of("cartpole", "force", 3)
        True
    """
    if scenario in (None, "nominal"):
        return None
    schedule = InjectionSchedule(low=2, horizon=get_task(task).horizon, seed=seed)
    return int(schedule.onsets(torch.tensor([0]), torch.tensor([0]))[0])


def _fallback(task: str, name: str, robust, damping_gain: float):
    if name == ROBUST:
        return robust
    if name == "damping":
        return lambda env: DampingFallback(env, gain=damping_gain, velocity_index=VELOCITY_INDEX[task])
    return lambda env: make_fallback(name, env)


def _records(task, scenario, seeds, runs) -> list[dict]:
    out = []
    for seed, run in zip(seeds, runs):
        last = run[-1]["next"]
        active = run["fallback_active"].flatten() if "fallback_active" in run.keys() else torch.zeros(len(run), dtype=bool)
        starts = active & ~torch.cat([torch.zeros(1, dtype=torch.bool), active[:-1]])
        rec = {"seed": seed, "return": round(float(last["episode_reward"]), 4), "steps": int(last["env_steps"]),
               "onset": onset_of(task, scenario, seed), "unsafe_at": int(last["unsafe_at"]),
               "takeover_at": int(active.nonzero()[0]) if active.any() else -1, "takeovers": int(starts.sum()),
               "fallback_steps": int(active.sum())}
        out.append(rec)
    return out


def run_batched(task, scenario, seeds, policy, detector=None, fallback=None, rule=None):
    """Episodes of ``policy`` for ``seeds``, stepped together as one SerialEnv; with a ``detector``, guarded by
    ``fallback`` (``None``: shadow mode, the monitor flags and the policy keeps control) under the switching
    ``rule`` (:class:`~torchrl_ood.fallback.FallbackPolicy`'s ``mode`` and ``m``; default the latch)."""
    env = SerialEnv(len(seeds), [partial(_env, task, scenario, s) for s in seeds])
    if detector is not None:
        env, policy = protect(env, detector, policy, fallback, **(rule or {"mode": "latch"}))
    runs = rollout_first_episodes(env, policy, get_task(task).horizon)
    env.close()
    return _records(task, scenario, seeds, runs), runs


def run_shadow(task, scenario, seeds, primary, detector, rule=None) -> tuple[list[dict], dict]:
    """The primary alone with the monitor in shadow mode: its episodes (``would_takeover_at``: where a fallback
    would have taken over) and the monitor's detection figures (AUROC, flag rates)."""
    records, runs = run_batched(task, scenario, seeds, primary, detector, None, rule)
    for rec in records:
        rec["would_takeover_at"], rec["takeover_at"], rec["takeovers"] = rec["takeover_at"], -1, 0
        rec["fallback_steps"] = 0
    s = summarize(runs)
    return records, {k: (None if v != v else round(v, 4)) for k, v in s.items()
                     if k in ("auroc", "flag_rate", "false_alarm_rate")}


class _FlagCondition:
    """``ConditionalPolicySwitch`` condition: the monitor's flag; remembers the env step of the first one."""

    def __init__(self):
        self.first = -1

    def __call__(self, td) -> torch.Tensor:
        flag = td["ood_flag"]
        if self.first < 0 and bool(flag.any()) and "env_steps" in td.keys():
            self.first = int(td["env_steps"])
        return flag


def run_switch(task, scenario, seeds, policy, detector, fallback) -> list[dict]:
    """Episodes under TorchRL's ``ConditionalPolicySwitch`` (``fallback`` stepped inside ``env.step`` while the
    monitor flags); one env per episode: the switch's partial steps need unlocked batched envs."""
    records = []
    for seed in seeds:
        condition = _FlagCondition()
        env = _env(task, scenario, seed).append_transform(OODTransform(detector))
        env = env.append_transform(ConditionalPolicySwitch(policy=fallback, condition=condition))
        with torch.no_grad():
            run = env.rollout(get_task(task).horizon, policy, break_when_any_done=True)
        (rec,) = _records(task, scenario, [seed], [run])
        rec["fallback_steps"] = rec["steps"] - len(run)  # the switch's steps are not in the rollout
        rec["takeover_at"] = condition.first if rec["fallback_steps"] > 0 else -1
        rec["takeovers"] = int(rec["fallback_steps"] > 0)
        records.append(rec)
    return records


def calibration_episodes(budgets) -> int:
    """Nominal calibration episodes for the monitors at ``budgets``: twice the threshold episodes the smallest
    budget needs (``fit_monitor`` then splits them into the same halves at every budget), at least enough for it.

    Example:
        >>> calibration_episodes([0.01, 0.05, 0.1, 0.2]), calibration_episodes([0.2])
        (198, 9)
    """
    needed = required_episodes(min(budgets))
    return max(2 * needed, needed + MIN_STANDARDISATION_EPISODES)


def fit_monitors(task: str, policy, cfg: dict) -> tuple[dict[float, ResidualDetector], dict]:
    """The task's calibrated monitor at ``cfg["budget"]`` and at each of ``cfg["budgets"]``: ``fit_monitor`` fits a
    PEDM on ``cfg["fit_episodes"]`` nominal episodes of ``policy`` and calibrates it on
    :func:`calibration_episodes` others; every other budget recalibrates that PEDM on the same episodes. Returns
    the monitors by budget and what the page records of them (episodes, seeds, thresholds)."""
    budgets = sorted({cfg["budget"], *cfg["budgets"]})
    seeds = {part: list(range(cfg["seed"] + first, cfg["seed"] + first + n)) for (part, first), n in
             zip(NOMINAL_SEEDS.items(), (cfg["fit_episodes"], calibration_episodes(budgets)))}
    train, calibration = (collect_episodes_batched(task, seeds[part], policy) for part in NOMINAL_SEEDS)
    monitor = fit_monitor(train, calibration, cfg["budget"], task=task, seed=cfg["seed"], max_epochs=cfg["max_epochs"])
    monitors = {b: monitor if b == cfg["budget"] else fit_monitor(None, calibration, b, base=monitor.base,
                                                                    seed=cfg["seed"]) for b in budgets}
    info = {"train_episodes": len(seeds["train"]), "calibration_episodes": len(seeds["calibration"]),
            "standardisation_episodes": monitor.calibration_["standardisation_episodes"],
            "threshold_episodes": monitor.calibration_["episodes"],
            "seeds": {part: [s[0], s[-1]] for part, s in seeds.items()},
            "thresholds": {f"{b:g}": float(m.threshold_) for b, m in monitors.items()}}
    return monitors, info


def switching_rule(cfg: dict) -> dict:
    """:class:`~torchrl_ood.fallback.FallbackPolicy`'s switching arguments from the config: ``mode``, and ``m``
    (``hand_back``: clear steps before control returns) for hysteresis.

    Example:
        >>> switching_rule({"mode": "hysteresis", "hand_back": 25})
        {'mode': 'hysteresis', 'm': 25}
    """
    hand_back = cfg.get("hand_back", 1)  # records made before the option have hysteresis's default, 1
    return {"mode": cfg["mode"]} | ({"m": hand_back} if cfg["mode"] == "hysteresis" else {})


def robust_path(task: str, cfg: dict) -> Path | None:
    """The robust fallback's policy file: ``cfg["robust"]`` (``--robust``: a candidate, for one task) or the
    task's shipped ``<task>-robust``; ``None`` when there is neither.

    Example:
        >>> robust_path("cartpole", {"robust": None}).name
        'cartpole-robust.safetensors'
    """
    if cfg.get("robust"):
        return Path(cfg["robust"])
    return POLICY_DIR / f"{robust_stem(task)}.safetensors" if robust_stem(task) in shipped_policies() else None


def evaluate_task(task: str, cfg: dict) -> dict:
    """Every condition on every row of ``task`` (see the module docstring): the task's result data."""
    started, load = time.perf_counter(), os.getloadavg()[0]
    primary = load_policy(task)
    path = robust_path(task, cfg)
    robust = None if path is None else load_policy(path=path, env=make_env(task))
    monitors, monitor_info = fit_monitors(task, primary, cfg)
    monitor = monitors[cfg["budget"]]
    fallbacks = ([ROBUST] if robust is not None else []) + list(cfg["fallbacks"])
    scenarios = cfg["scenarios"] or [s.scenario for s in list_scenarios(task, severity="severe")]
    rule = switching_rule(cfg)
    rows = []
    for i, scenario in enumerate([None, *scenarios]):
        seeds = [cfg["seed"] + 1000 * (i + 1) + k for k in range(cfg["episodes"])]
        shadow, detection = run_shadow(task, scenario, seeds, primary, monitor, rule)
        conditions = {"primary": shadow}
        if robust is not None:
            conditions[ROBUST] = run_batched(task, scenario, seeds, robust)[0]
        for name in fallbacks:
            conditions[f"guarded:{name}"] = run_batched(task, scenario, seeds, primary, monitor,
                                                        _fallback(task, name, robust, cfg["damping_gain"]),
                                                        rule)[0]
        if robust is not None and cfg["switch"]:
            conditions[f"switch:{ROBUST}"] = run_switch(task, scenario, seeds, primary, monitor, robust)
        tradeoff = {} if robust is None else {
            f"{b:g}": run_batched(task, scenario, seeds, primary, m, robust, rule)[0]
            for b, m in monitors.items() if b != cfg["budget"]}
        rows.append({"scenario": scenario or "nominal", "seeds": seeds, "detection": detection,
                     "conditions": conditions, "tradeoff": tradeoff})
        print(f"  {task} {scenario or 'nominal'}: " + fallback_report.row_line(rows[-1]), flush=True)
    return {"task": task, "env_id": get_task(task).env_id, "horizon": get_task(task).horizon,
            "monitor": monitor_info, "unsafe_event": fallback_report.unsafe_event(task),
            "wall_s": round(time.perf_counter() - started, 1), "load_average": [load, os.getloadavg()[0]],
            "rows": rows}


def run(cfg: dict, out: Path = DATA, command: str = "torchrl-ood fallback-eval", merge: bool = False) -> dict:
    """Measure every task of ``cfg["tasks"]`` and write the result data (``out``) that renders the page.

    With ``merge``, the other tasks already in ``out`` are kept (each task records its own command, date, config
    and policy hashes; the file's ``policies`` are their union)."""
    torch.set_num_threads(cfg["threads"])
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 20_000))  # ConditionalPolicySwitch recurses per step
    shipped = shipped_tasks()
    missing = [t for t in cfg["tasks"] if t not in shipped]
    if missing:
        raise SystemExit(f"fallback-eval: no shipped policy for {missing} (shipped: {shipped})")
    if cfg.get("robust") and (len(cfg["tasks"]) != 1 or not Path(cfg["robust"]).is_file()):
        raise SystemExit(f"fallback-eval: --robust takes the policy file of one task's fallback; got "
                         f"{cfg['robust']!r} for tasks {cfg['tasks']}")
    machine = f"2-core shared CPU ({platform.machine()}), {cfg['threads']} torch thread"
    results = []
    for task in cfg["tasks"]:
        res = evaluate_task(task, cfg)
        res.update(command=command, machine=machine, date=_now(), config=cfg, provenance=provenance(),
                   policies=_policies(task, cfg))
        results.append(res)
    if merge and Path(out).is_file():
        kept = [r for r in json.loads(Path(out).read_text())["tasks"] if r["task"] not in cfg["tasks"]]
        results = sorted(kept + results, key=lambda r: list(TASKS).index(r["task"]))
    data = {"command": command, "machine": machine, "date": _now(), "config": cfg,
            "seeds": {"monitor": {part: f"config seed + {first} + episode" for part, first in NOMINAL_SEEDS.items()},
                      "rows": "config seed + 1000 * (row + 1) + episode"},
            "policies": {k: v for r in results for k, v in r["policies"].items()},
            "renderer": "torchrl_ood.apps.fallback_report:render", "torch": torch.__version__, "tasks": results,
            "provenance": provenance()}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fallback_report.write(data, Path(out))
    print(f"wrote {out}; regenerate the page with `torchrl-ood docs-pages`")
    return data


def _policies(task: str, cfg: dict) -> dict[str, str]:
    """SHA-256 of the primary and of the robust fallback evaluated (a ``--robust`` candidate under its file's
    stem)."""
    hashes = {task: policy_sha256(task)}
    path = robust_path(task, cfg)
    if path is not None:
        hashes[path.stem if cfg.get("robust") else robust_stem(task)] = policy_sha256(path=path)
    return hashes


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def _cli(args) -> int:
    cfg = {"tasks": args.tasks, "fallbacks": args.fallbacks, "mode": args.mode, "hand_back": args.hand_back,
           "episodes": args.episodes,
           "budget": args.budget, "budgets": args.budgets, "fit_episodes": args.fit_episodes,
           "max_epochs": args.max_epochs, "scenarios": args.scenarios, "seed": args.seed, "threads": args.threads,
           "damping_gain": args.damping_gain, "switch": not args.no_switch, "robust": args.robust}
    command = "torchrl-ood " + " ".join(shlex.quote(a) for a in sys.argv[1:]) \
        if sys.argv[1:2] == ["fallback-eval"] else "torchrl-ood fallback-eval"
    run(cfg, Path(args.out), command, merge=args.merge)
    return 0


def register_cli(subparsers) -> None:
    """Add ``fallback-eval`` to the ``torchrl-ood`` command line.

    Example:
        $ torchrl-ood fallback-eval --tasks cartpole --episodes 20
    """
    p = subparsers.add_parser("fallback-eval", help="guarded control vs primary and fallbacks alone, per severe fault")
    p.add_argument("--tasks", nargs="+", default=["cartpole", "dm-cartpole"], help="suite tasks with a shipped policy")
    p.add_argument("--fallbacks", nargs="*", default=list(FALLBACKS), choices=list(FALLBACKS),
                   help="stock fallbacks (the task's robust fallback is added when shipped)")
    p.add_argument("--mode", default="latch", choices=["immediate", "latch", "hysteresis"])
    p.add_argument("--hand-back", type=int, default=1, metavar="M",
                   help="hysteresis: consecutive clear steps before control returns to the primary")
    p.add_argument("--episodes", type=int, default=20, help="episodes per row and condition")
    p.add_argument("--budget", type=float, default=0.05,
                   help="the monitor's per-episode false-alarm rate for every condition (default: %(default)s)")
    p.add_argument("--budgets", type=float, nargs="*", default=[0.01, 0.05, 0.1, 0.2],
                   help="budgets of the trade-off table (guarded by the robust fallback; default: %(default)s)")
    p.add_argument("--fit-episodes", type=int, default=20, help="nominal episodes that train the monitor's PEDM "
                   "(the calibration episodes are others: twice the threshold episodes the smallest budget needs)")
    p.add_argument("--max-epochs", type=int, default=40)
    p.add_argument("--scenarios", nargs="+", default=None, help="default: every severe scenario of the task")
    p.add_argument("--damping-gain", type=float, default=0.1, help="gain of the damping fallback")
    p.add_argument("--no-switch", action="store_true", help="skip the ConditionalPolicySwitch condition")
    p.add_argument("--robust", default=None, metavar="FILE",
                   help="a TD3 actor file (safetensors) to evaluate as the robust fallback of the one task in "
                        "--tasks (default: the task's shipped <task>-robust)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=str(DATA), help="result data (JSON) the page is rendered from")
    p.add_argument("--merge", action="store_true", help="keep the other tasks already in --out")
    p.set_defaults(func=_cli)
