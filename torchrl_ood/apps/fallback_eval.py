"""``torchrl-ood fallback-eval``: what guarded control buys, per task, severe fault and fallback, as result data.

For each task: fit the task's monitor (PEDM, the task's architecture) on nominal episodes of the shipped primary
policy and calibrate its threshold on held-out ones; then, per row (nominal and every severe scenario, the fault
injected at a step drawn per episode: the paper's protocol), run the same ``episodes`` env seeds (so the same
onsets) under every condition:

- ``primary``: the primary alone, the monitor in shadow mode (its flags and the take-overs it *would* cause);
- ``robust``: the task's robust fallback (``trainers/policies/<task>-robust``, domain-randomised TD3) alone;
- ``guarded:<fallback>``: :class:`~torchrl_ood.fallback.FallbackPolicy` (``--mode``, latch by default) handing
  control from the primary to ``robust`` or a stock fallback (``neutral``, ``hold``, ``damping``);
- ``switch:robust``: TorchRL's ``ConditionalPolicySwitch`` (the peer mechanism: a transform that steps the
  robust policy inside ``env.step`` while the monitor flags).

Every episode records its return, env steps, fault onset, first unsafe step (:mod:`torchrl_ood.envs.safety`),
first take-over and number of take-overs; :mod:`torchrl_ood.apps.fallback_report` summarises them (means with
95 % intervals) and renders ``docs/fallback-results.md`` from ``docs/data/fallback-results.json``.

Example:
    $ torchrl-ood fallback-eval --tasks cartpole dm-cartpole --episodes 20
"""
from __future__ import annotations

import argparse
import datetime
import json
import platform
import shlex
import sys
import time
from functools import partial
from pathlib import Path

import torch
from torchrl.envs import Compose, ConditionalPolicySwitch, RewardSum, SerialEnv, StepCounter

from torchrl_ood.apps import fallback_report
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.envs import TASKS, get_task, list_scenarios, make_env
from torchrl_ood.envs.safety import UnsafeTracker
from torchrl_ood.evaluation import collect_episodes, rollout_first_episodes, split_episodes
from torchrl_ood.fallback import FALLBACKS, DampingFallback, make_fallback, protect
from torchrl_ood.hooks import summarize
from torchrl_ood.provenance import provenance
from torchrl_ood.trainers.loader import POLICY_DIR, load_policy, policy_sha256, shipped_policies, shipped_tasks
from torchrl_ood.transforms import InjectionSchedule, OODTransform

DATA = Path(__file__).resolve().parents[2] / "docs" / "data" / "fallback-results.json"
ROBUST = "robust"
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


def run_batched(task, scenario, seeds, policy, detector=None, fallback=None, mode="latch"):
    """Episodes of ``policy`` for ``seeds``, stepped together as one SerialEnv; with a ``detector``, guarded by
    ``fallback`` (``None``: shadow mode, the monitor flags and the policy keeps control)."""
    env = SerialEnv(len(seeds), [partial(_env, task, scenario, s) for s in seeds])
    if detector is not None:
        env, policy = protect(env, detector, policy, fallback, mode)
    runs = rollout_first_episodes(env, policy, get_task(task).horizon)
    env.close()
    return _records(task, scenario, seeds, runs), runs


def run_shadow(task, scenario, seeds, primary, detector, mode="latch") -> tuple[list[dict], dict]:
    """The primary alone with the monitor in shadow mode: its episodes (``would_takeover_at``: where a fallback
    would have taken over) and the monitor's detection figures (AUROC, flag rates)."""
    records, runs = run_batched(task, scenario, seeds, primary, detector, None, mode)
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


def fit_pedm(task: str, policy, episodes: int, validation: int, max_epochs: int, rule: str, seed: int):
    """The task's monitor: PEDM fitted on nominal episodes of ``policy``, threshold ``rule`` on ``validation``."""
    torch.manual_seed(seed)
    train, val = split_episodes(collect_episodes(make_env(task, seed=seed), policy, episodes), validation)
    detector = PEDM.fit(train, seed=seed, max_epochs=max_epochs, progress=False, **get_task(task).pedm_kwargs())
    return detector.calibrate(val, rule=rule), train.numel() + val.numel()


def evaluate_task(task: str, cfg: dict) -> dict:
    """Every condition on every row of ``task`` (see the module docstring): the task's result data."""
    started = time.perf_counter()
    primary = load_policy(task)
    robust = load_policy(path=POLICY_DIR / f"{robust_stem(task)}.safetensors", env=make_env(task)) \
        if robust_stem(task) in shipped_policies() else None
    detector, transitions = fit_pedm(task, primary, cfg["fit_episodes"], cfg["validation"], cfg["max_epochs"],
                                        cfg["rule"], cfg["seed"])
    fallbacks = ([ROBUST] if robust is not None else []) + list(cfg["fallbacks"])
    scenarios = cfg["scenarios"] or [s.scenario for s in list_scenarios(task, severity="severe")]
    rows = []
    for i, scenario in enumerate([None, *scenarios]):
        seeds = [cfg["seed"] + 1000 * (i + 1) + k for k in range(cfg["episodes"])]
        shadow, detection = run_shadow(task, scenario, seeds, primary, detector, cfg["mode"])
        conditions = {"primary": shadow}
        if robust is not None:
            conditions[ROBUST] = run_batched(task, scenario, seeds, robust)[0]
        for name in fallbacks:
            conditions[f"guarded:{name}"] = run_batched(task, scenario, seeds, primary, detector,
                                                        _fallback(task, name, robust, cfg["damping_gain"]),
                                                        cfg["mode"])[0]
        if robust is not None and cfg["switch"]:
            conditions[f"switch:{ROBUST}"] = run_switch(task, scenario, seeds, primary, detector, robust)
        rows.append({"scenario": scenario or "nominal", "seeds": seeds, "detection": detection,
                     "conditions": conditions})
        print(f"  {task} {scenario or 'nominal'}: " + fallback_report.row_line(rows[-1]), flush=True)
    return {"task": task, "env_id": get_task(task).env_id, "horizon": get_task(task).horizon,
            "fit_transitions": transitions, "threshold": float(detector.threshold_),
            "unsafe_event": fallback_report.unsafe_event(task), "wall_s": round(time.perf_counter() - started, 1),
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
    machine = f"2-core shared CPU ({platform.machine()}), {cfg['threads']} torch thread"
    results = []
    for task in cfg["tasks"]:
        res = evaluate_task(task, cfg)
        res.update(command=command, machine=machine, date=_now(), config=cfg,
                   policies={s: policy_sha256(s) for s in (task, robust_stem(task)) if s in shipped_policies()})
        results.append(res)
    if merge and Path(out).is_file():
        kept = [r for r in json.loads(Path(out).read_text())["tasks"] if r["task"] not in cfg["tasks"]]
        results = sorted(kept + results, key=lambda r: list(TASKS).index(r["task"]))
    data = {"command": command, "machine": machine, "date": _now(), "config": cfg,
            "seeds": {"fit": "config seed", "rows": "config seed + 1000 * (row + 1) + episode"},
            "policies": {k: v for r in results for k, v in r["policies"].items()},
            "renderer": "torchrl_ood.apps.fallback_report:render", "torch": torch.__version__, "tasks": results,
            "provenance": provenance()}
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fallback_report.write(data, Path(out))
    print(f"wrote {out}; regenerate the page with `torchrl-ood docs-pages`")
    return data


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def _cli(args) -> int:
    cfg = {"tasks": args.tasks, "fallbacks": args.fallbacks, "mode": args.mode, "episodes": args.episodes,
           "fit_episodes": args.fit_episodes, "validation": args.validation, "max_epochs": args.max_epochs,
           "rule": args.rule, "scenarios": args.scenarios, "seed": args.seed, "threads": args.threads,
           "damping_gain": args.damping_gain, "switch": not args.no_switch}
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
    p.add_argument("--fallbacks", nargs="+", default=list(FALLBACKS), choices=list(FALLBACKS),
                   help="stock fallbacks (the task's robust fallback is added when shipped)")
    p.add_argument("--mode", default="latch", choices=["immediate", "latch", "hysteresis"])
    p.add_argument("--episodes", type=int, default=20, help="episodes per row and condition")
    p.add_argument("--fit-episodes", type=int, default=20, help="nominal episodes to fit and calibrate the monitor")
    p.add_argument("--validation", type=int, default=5, help="of those, held out to calibrate the threshold")
    p.add_argument("--max-epochs", type=int, default=40)
    p.add_argument("--rule", default="max", help="threshold rule: mean, max, k_max, quantile")
    p.add_argument("--scenarios", nargs="+", default=None, help="default: every severe scenario of the task")
    p.add_argument("--damping-gain", type=float, default=0.1, help="gain of the damping fallback")
    p.add_argument("--no-switch", action="store_true", help="skip the ConditionalPolicySwitch condition")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=str(DATA), help="result data (JSON) the page is rendered from")
    p.add_argument("--merge", action="store_true", help="keep the other tasks already in --out")
    p.set_defaults(func=_cli)
