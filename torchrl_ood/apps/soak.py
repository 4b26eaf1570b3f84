"""``torchrl-ood soak``: many monitored steps on a batched env, checking that memory and speed stay flat.

A :class:`~torchrl.envs.SerialEnv` of ``envs`` copies of a task (optionally perturbed) carries an
:class:`~torchrl_ood.OODTransform` and an ``InitTracker``; a :class:`~torchrl_ood.FallbackPolicy` guards the
primary policy (the task's shipped TD3 actor, or uniform random actions). The loop steps with
``env.step_and_maybe_reset`` (sub-envs reset on their own, nothing is stored) and, every ``window`` steps (one step =
one sub-env transition), records the process's resident memory (``VmRSS`` from ``/proc/self/status``) and the
window's steps/s.

Pass / fail, after a warm-up share of the run (allocator and caches settle):

- memory: the last window's RSS exceeds the first post-warm-up window's by at most
  ``max(rss_tolerance_mb, rss_tolerance_frac x RSS)``;
- speed: the median steps/s of the last ``compare`` windows is at least ``1 - speed_tolerance`` times the median
  of the first ``compare`` post-warm-up windows.

On a shared machine other processes move both numbers: compare runs made under the same load, and read the
per-window table, not just the verdict.

Example:
    >>> from torchrl_ood.apps.soak import SoakConfig, run_soak
    >>> report = run_soak(SoakConfig(task="cartpole", steps=400, envs=2, window=100, fit_episodes=2,
    ...                              fit_epochs=1, progress=False))
    >>> report["steps"], len(report["windows"])
    (400, 4)
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import statistics
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import torch
from torchrl.envs import InitTracker, SerialEnv, TransformedEnv
from torchrl.envs.utils import RandomPolicy

from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.envs import get_task, make_env
from torchrl_ood.evaluation import collect_episodes, split_episodes
from torchrl_ood.fallback import FallbackPolicy, make_fallback
from torchrl_ood.trainers import load_policy, shipped_tasks
from torchrl_ood.transforms.ood import OODTransform


@dataclass
class SoakConfig:
    """What the soak runs.

    Attributes:
        task: suite task (``torchrl_ood.envs.TASKS``).
        steps: monitored sub-env steps in total (rounded up to whole batched steps).
        envs: sub-envs of the SerialEnv.
        scenario: a suite scenario applied to every sub-env (None: nominal), at ``severity``.
        severity: ``"minor"`` or ``"severe"``.
        policy: ``"shipped"`` (falls back to random when the task has none) or ``"random"``.
        fallback: stock fallback name, ``"neutral"`` or ``"hold"`` (see :func:`make_fallback`; ``"damping"``
            reads the MuJoCo state of one unbatched env, so it does not apply to the batched soak env).
        mode: FallbackPolicy mode.
        detector: path of a saved detector; None fits a small PEDM on ``fit_episodes`` nominal episodes.
        fit_episodes, fit_epochs: size of that fit.
        window: steps per measurement window.
        warmup: share of the windows ignored before the reference window.
        compare: windows whose median steps/s are compared at the start and the end.
        rss_tolerance_mb, rss_tolerance_frac: allowed RSS growth (the larger of the two).
        speed_tolerance: allowed relative drop of the median steps/s.
        seed: seeds the envs, the fit and the random actions.
        threads: torch threads.
        progress: print every window.

    Example:
        >>> cfg = SoakConfig(task="halfcheetah", steps=200_000, scenario="sensor_noise", fallback="hold")
        >>> cfg.envs, cfg.window
        (8, 20000)
    """

    task: str = "cartpole"
    steps: int = 1_000_000
    envs: int = 8
    scenario: str | None = None
    severity: str = "severe"
    policy: str = "shipped"
    fallback: str = "neutral"
    mode: str = "latch"
    detector: str | None = None
    fit_episodes: int = 8
    fit_epochs: int = 10
    window: int = 20_000
    warmup: float = 0.1
    compare: int = 3
    rss_tolerance_mb: float = 16.0
    rss_tolerance_frac: float = 0.02
    speed_tolerance: float = 0.2
    seed: int = 0
    threads: int = 1
    progress: bool = True


def rss_mb() -> float:
    """Resident memory of this process in MiB (``VmRSS`` of ``/proc/self/status``; ``ru_maxrss`` elsewhere)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _detector(cfg: SoakConfig) -> OODDetector:
    if cfg.detector is not None:
        return OODDetector.load(cfg.detector)
    torch.manual_seed(cfg.seed)
    data = collect_episodes(make_env(cfg.task, seed=cfg.seed), None, cfg.fit_episodes)
    train, validation = split_episodes(data, max(1, cfg.fit_episodes // 4))
    detector = PEDM.fit(train, validation=validation, hidden=(64, 64), max_epochs=cfg.fit_epochs, particles=32,
                        seed=cfg.seed, progress=False)
    return detector.calibrate(validation, rule="max")


def _sub_env(task: str, scenario: str | None, severity: str, seed: int):
    return make_env(task, scenario, severity, seed=seed)


def build(cfg: SoakConfig):
    """The monitored batched env and the guarded policy of a soak run: ``(env, policy, detector)``."""
    detector = _detector(cfg)
    factories = [partial(_sub_env, cfg.task, cfg.scenario, cfg.severity, cfg.seed + 1 + i) for i in range(cfg.envs)]
    env = TransformedEnv(SerialEnv(cfg.envs, factories), OODTransform(detector))
    env.append_transform(InitTracker())
    if cfg.policy == "shipped" and cfg.task in shipped_tasks():
        primary = load_policy(cfg.task)
    elif cfg.policy in ("shipped", "random"):
        primary = RandomPolicy(env.full_action_spec)
    else:
        raise ValueError(f"policy must be 'shipped' or 'random', got {cfg.policy!r}")
    fallback = make_fallback(cfg.fallback, env)
    return env, FallbackPolicy(primary, fallback, mode=cfg.mode, env=env), detector


def _verdict(cfg: SoakConfig, windows: list[dict]) -> dict:
    start = min(int(cfg.warmup * len(windows)), max(0, len(windows) - 2))
    body = windows[start:]
    k = max(1, min(cfg.compare, len(body) // 2))
    first, last = body[:k], body[-k:]
    rss_start, rss_end = body[0]["rss_mb"], body[-1]["rss_mb"]
    allowed = max(cfg.rss_tolerance_mb, cfg.rss_tolerance_frac * rss_start)
    speed_start = statistics.median(w["steps_per_s"] for w in first)
    speed_end = statistics.median(w["steps_per_s"] for w in last)
    memory_ok = rss_end - rss_start <= allowed
    speed_ok = speed_end >= (1 - cfg.speed_tolerance) * speed_start
    return {"reference_window": start, "rss_start_mb": rss_start, "rss_end_mb": rss_end,
            "rss_growth_mb": rss_end - rss_start, "rss_allowed_mb": allowed, "memory_ok": memory_ok,
            "steps_per_s_start": speed_start, "steps_per_s_end": speed_end, "speed_ratio": speed_end / speed_start,
            "speed_ok": speed_ok, "passed": memory_ok and speed_ok}


def run_soak(cfg: SoakConfig) -> dict:
    """Run the soak; returns the config, per-window measurements, totals and the verdict (see the module doc).

    A ``KeyboardInterrupt`` (Ctrl-C, SIGINT) after the first complete window ends the run early with a report
    (``interrupted=True``) over the windows completed so far.
    """
    torch.set_num_threads(cfg.threads)
    get_task(cfg.task)
    env, policy, detector = build(cfg)
    transform = env.transform[0]
    torch.manual_seed(cfg.seed)
    rss_before = rss_mb()
    windows, flags, active, resets = [], 0, 0, 0
    done_steps, window_steps = 0, 0
    started = window_start = time.perf_counter()
    interrupted = False
    try:
        with torch.no_grad():
            td = env.reset()
            while done_steps < cfg.steps:
                td = policy(td)
                step, td = env.step_and_maybe_reset(td)
                flags += int(step["next", "ood_flag"].sum())
                active += int(step["fallback_active"].sum())
                resets += int(step["next", "done"].sum())
                done_steps += cfg.envs
                window_steps += cfg.envs
                if window_steps >= cfg.window or done_steps >= cfg.steps:
                    now = time.perf_counter()
                    windows.append({"steps": done_steps, "steps_per_s": window_steps / (now - window_start),
                                    "rss_mb": rss_mb()})
                    if cfg.progress:
                        w = windows[-1]
                        print(f"{w['steps']:>10,d} steps  {w['steps_per_s']:8.0f} steps/s  "
                              f"RSS {w['rss_mb']:7.1f} MiB", flush=True)
                    window_start, window_steps = now, 0
    except KeyboardInterrupt:  # Ctrl-C / SIGINT: stop and report the complete windows measured so far
        interrupted = True
        if not windows:
            env.close()
            raise
    elapsed = time.perf_counter() - started
    threads = torch.get_num_threads()
    env.close()  # torchrl's batched envs raise the thread count again on close
    torch.set_num_threads(cfg.threads)
    return {
        "config": dataclasses.asdict(cfg), "detector": type(detector).__name__, "steps": done_steps,
        "wall_s": elapsed, "steps_per_s": done_steps / elapsed, "rss_before_mb": rss_before,
        "flag_rate": flags / done_steps, "fallback_rate": active / done_steps, "episodes_ended": resets,
        "detector_errors": transform.error_count, "torch_threads": threads, "interrupted": interrupted,
        "windows": windows, "verdict": _verdict(cfg, windows),
    }


def _cli(args) -> int:
    fields = {f.name for f in dataclasses.fields(SoakConfig)}
    cfg = SoakConfig(**{k: v for k, v in vars(args).items() if k in fields})
    report = run_soak(cfg)
    v = report["verdict"]
    print(f"{report['steps']:,d} monitored steps ({cfg.envs} x {cfg.task}, {cfg.scenario or 'nominal'}, "
          f"{cfg.fallback} fallback, {cfg.mode}) in {report['wall_s']:.0f} s, {report['steps_per_s']:.0f} steps/s, "
          f"{report['torch_threads']} torch thread(s); flag rate {report['flag_rate']:.3f}, fallback rate "
          f"{report['fallback_rate']:.3f}, {report['episodes_ended']} episodes ended"
          f"{' (interrupted: stopped before --steps)' if report['interrupted'] else ''}")
    print(f"RSS {v['rss_start_mb']:.1f} -> {v['rss_end_mb']:.1f} MiB (growth {v['rss_growth_mb']:+.1f}, allowed "
          f"{v['rss_allowed_mb']:.1f}): {'ok' if v['memory_ok'] else 'FAIL'}; steps/s {v['steps_per_s_start']:.0f} -> "
          f"{v['steps_per_s_end']:.0f} (x{v['speed_ratio']:.2f}): {'ok' if v['speed_ok'] else 'FAIL'}; "
          f"{'PASS' if v['passed'] else 'FAIL'}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1))
    return 0 if v["passed"] else 1


def register_cli(subparsers) -> None:
    d = SoakConfig()
    p = subparsers.add_parser("soak", help="long monitored run on a batched env: memory and steps/s, start vs end",
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--task", default=d.task)
    p.add_argument("--steps", type=int, default=d.steps, help="monitored sub-env steps in total")
    p.add_argument("--envs", type=int, default=d.envs, help="sub-envs of the SerialEnv")
    p.add_argument("--scenario", default=d.scenario, help="suite scenario for every sub-env (default nominal)")
    p.add_argument("--severity", default=d.severity, choices=["minor", "severe"])
    p.add_argument("--policy", default=d.policy, choices=["shipped", "random"])
    p.add_argument("--fallback", default=d.fallback, choices=["neutral", "hold"])
    p.add_argument("--mode", default=d.mode, choices=["immediate", "latch", "hysteresis"])
    p.add_argument("--detector", default=d.detector, help="saved detector; default: fit a small PEDM")
    p.add_argument("--fit-episodes", type=int, default=d.fit_episodes)
    p.add_argument("--fit-epochs", type=int, default=d.fit_epochs)
    p.add_argument("--window", type=int, default=d.window, help="steps per measurement window")
    p.add_argument("--warmup", type=float, default=d.warmup, help="share of windows before the reference")
    p.add_argument("--compare", type=int, default=d.compare, help="windows compared at the start and the end")
    p.add_argument("--rss-tolerance-mb", type=float, default=d.rss_tolerance_mb)
    p.add_argument("--rss-tolerance-frac", type=float, default=d.rss_tolerance_frac)
    p.add_argument("--speed-tolerance", type=float, default=d.speed_tolerance)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=d.threads)
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--out", default=None, help="write the JSON report here")
    p.set_defaults(func=_cli)
