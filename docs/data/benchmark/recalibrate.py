"""Does one calibration set hold its false-alarm rate? ``fit_monitor`` recalibrated on many disjoint sets of fresh
nominal episodes, each judged on the same large held-out set, in both calibration modes.

usage: recalibrate.py RUN_DIR TASK CACHE_DIR OUT_JSON [--sets 40] [--per-set 100] [--held-out 1000]

On a stored full-protocol run (``torchrl-ood benchmark``): the run's fitted PEDM is the base of every monitor (no
training here). ``sets * per_set`` calibration episodes and ``held_out`` test episodes of the shipped policy are
collected once into CACHE_DIR (resumable, 100 episodes per file) with seeds of their own
(``BenchmarkConfig.episode_seed(task, "recalibration" / "recalibration-held-out", i)``, none shared with the run);
each judged set's result is cached there too, so ``--max-new-sets`` splits the work into short jobs.
Each set calibrates ``fit_monitor(None, set, 0.05, base=pedm, confidence=c)`` for ``c`` in (None, 0.9); its
held-out false-alarm rate is the share of held-out episodes whose maximum exceeds its threshold. The record holds
every set's rate, and the share of sets above the 5 % target beside what the Beta law of the order statistic
predicts once the held-out set's own sampling is added (Monte Carlo), so "within sampling" is a figure.
"""
import argparse
import copy
import datetime
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from scipy import stats

from torchrl_ood.benchmark.config import BenchmarkConfig
from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.data import episode_steps, read_transitions
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.detectors.episode_calibration import confident_rank, conformal_rank
from torchrl_ood.envs import get_task, make_env
from torchrl_ood.evaluation import flat_episodes, run_episodes_batched
from torchrl_ood.monitor import fit_monitor, split_calibration
from torchrl_ood.provenance import provenance
from torchrl_ood.trainers.loader import policy_sha256, resolve_policy

TARGET, CONFIDENCE, CHUNK = 0.05, 0.9, 100


def episodes(task: str, condition: str, count: int, cache: Path, policy) -> torch.Tensor:
    """``count`` nominal episodes of ``condition``'s seeds, collected 10 at a time and cached per 100."""
    config, horizon, parts = BenchmarkConfig(tasks=[task]), get_task(task).horizon, []
    for start in range(0, count, CHUNK):
        path = cache / f"{task}-{condition}-{start}.pt"
        if not path.exists():
            runs = []
            for first in range(start, min(start + CHUNK, count), 10):
                kwargs = [dict(task=task, seed=config.episode_seed(task, condition, i))
                          for i in range(first, min(first + 10, count))]
                runs += run_episodes_batched(make_env, kwargs, policy, horizon)
            torch.save(flat_episodes(runs).select("observation", "action", ("next", "observation"),
                                                  ("next", "done"), ("collector", "traj_ids")), path)
            print(f"collected {path.name}", flush=True)
        part = torch.load(path, weights_only=False)
        part["collector", "traj_ids"] += start
        parts.append(part)
    return torch.cat(parts)


_FORWARD: dict = {}


def held_out_maxima(monitor, test) -> torch.Tensor:
    """``monitor.episode_maxima(test)`` with the base PEDM's forward pass over ``test`` computed once for every
    set (it does not depend on the set: only the whitening and the laws that follow it do)."""
    transitions = read_transitions(test, monitor.keys)
    if not _FORWARD:
        _FORWARD["residuals"] = [monitor._residuals(transitions.select(slice(i, i + 8192)))
                                 for i in range(0, len(transitions), 8192)]
    z = torch.cat([monitor._whiten(w, d) for w, d in _FORWARD["residuals"]])
    episode, step = episode_steps(transitions.episode)
    scores = monitor._score_of(monitor._run(z, episode, step)).double()
    maxima = torch.full((int(episode.max()) + 1,), -math.inf, dtype=torch.float64)
    return maxima.scatter_reduce(0, episode, scores, reduce="amax")


def judge(part, test, pedm, modes: dict, check: bool) -> dict:
    """Held-out alarms of one calibration set's monitor in each mode. Both modes split a set alike (the threshold
    part is max(required, half) of it), so they share the standardisation and differ only in the order statistic:
    one ``fit_monitor`` per set, recalibrated on its threshold part per mode (checked against ``fit_monitor`` in
    that mode when ``check``)."""
    monitor = fit_monitor(None, part, TARGET, base=pedm)
    threshold_part = split_calibration(part, TARGET)[1]
    maxima, alarms = held_out_maxima(monitor, test), {}
    if check:  # the cached forward pass gives what the public path gives
        torch.testing.assert_close(maxima, monitor.episode_maxima(test).double())
    for mode, confidence in modes.items():
        threshold = copy.deepcopy(monitor).calibrate(threshold_part, target=TARGET, confidence=confidence).threshold_
        if check:
            direct = fit_monitor(None, part, TARGET, confidence=confidence, base=pedm)
            assert direct.threshold_ == threshold, (mode, direct.threshold_, threshold)
        alarms[mode] = int((maxima > threshold).sum())
    return alarms


def predicted_exceed(n_threshold: int, rank: int, held_out: int, draws: int = 200_000) -> float:
    """P(held-out share > TARGET) when the true rate is Beta(n + 1 - rank, rank) and the held-out count Binomial."""
    rng = np.random.default_rng(0)
    rates = stats.beta.rvs(n_threshold + 1 - rank, rank, size=draws, random_state=rng)
    return float((rng.binomial(held_out, rates) > TARGET * held_out).mean())


def main() -> None:
    parser = argparse.ArgumentParser()
    for name in ("run", "task", "cache", "out"):
        parser.add_argument(name)
    parser.add_argument("--sets", type=int, default=40)
    parser.add_argument("--per-set", type=int, default=100)
    parser.add_argument("--held-out", type=int, default=1000)
    parser.add_argument("--collect-only", action="store_true", help="fill CACHE_DIR and stop")
    parser.add_argument("--max-new-sets", type=int, default=-1, help="judge at most this many new sets, then stop")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    policy, _ = resolve_policy(args.task, "shipped")
    pedm = OODDetector.load(RunStore(args.run).model_path(args.task, "PEDM"))
    start, load_start = time.perf_counter(), [round(x, 2) for x in os.getloadavg()]
    calibration = episodes(args.task, "recalibration", args.sets * args.per_set, cache, policy)
    test = episodes(args.task, "recalibration-held-out", args.held_out, cache, policy)
    collect_s, timing = time.perf_counter() - start, cache / f"{args.task}-collect.json"
    if collect_s > 1 or not timing.exists():  # this invocation collected: its wall time and load are the record's
        timing.write_text(json.dumps({"collect_s": round(collect_s, 1), "load_average_start": load_start,
                                      "load_average_end": [round(x, 2) for x in os.getloadavg()]}))
    if args.collect_only:
        return
    ids = calibration["collector", "traj_ids"]
    modes = {"average (confidence=None)": None, f"confidence={CONFIDENCE}": CONFIDENCE}
    rows = {mode: [] for mode in modes}
    fresh, judged = 0, []
    for index in range(args.sets):
        done = cache / f"{args.task}-set-{index}.json"
        if not done.exists():
            if fresh == args.max_new_sets:
                print(f"stopped after {fresh} new sets; rerun to go on", flush=True)
                return
            part = calibration[(ids >= index * args.per_set) & (ids < (index + 1) * args.per_set)]
            began = time.perf_counter()
            alarms = judge(part, test, pedm, modes, check=fresh == 0)
            done.write_text(json.dumps({"alarms": alarms, "seconds": round(time.perf_counter() - began, 1),
                                        "load_average": [round(x, 2) for x in os.getloadavg()]}))
            fresh += 1
        judged.append(json.loads(done.read_text()))
        for mode, alarms in judged[-1]["alarms"].items():
            rows[mode].append(alarms)
        print(f"set {index}: {judged[-1]['alarms']} of {args.held_out}", flush=True)
    summary = []
    for mode, confidence in modes.items():
        n = int(split_calibration(calibration[ids < args.per_set], TARGET, confidence=confidence)[1]
                ["collector", "traj_ids"].unique().numel())
        rank = conformal_rank(n, TARGET) if confidence is None else confident_rank(n, TARGET, confidence)
        rates = np.array(rows[mode]) / args.held_out
        summary.append({"mode": mode, "threshold_episodes": n, "rank": rank, "mean_rate": float(rates.mean()),
                        "min_rate": float(rates.min()), "max_rate": float(rates.max()),
                        "exceed": int((rates > TARGET).sum()), "sets": args.sets,
                        "exceed_ci": [round(x, 4) for x in stats.binomtest(int((rates > TARGET).sum()),
                                                                             args.sets).proportion_ci()],
                        "predicted_exceed": round(predicted_exceed(n, rank, args.held_out), 4),
                        "alarms": rows[mode]})
    record = {
        "renderer": "torchrl_ood.benchmark.report:render_recalibration",
        "command": f"python docs/data/benchmark/recalibrate.py RUN {args.task} CACHE docs/data/recalibration.json "
                   f"--sets {args.sets} --per-set {args.per_set} --held-out {args.held_out} (RUN: the task's stored "
                   "full-protocol run, whose PEDM is every monitor's base)",
        "machine": "AMD EPYC, 2 cores, 1 torch thread, one job per core",
        "date": datetime.date.today().isoformat(),
        "config": {"task": args.task, "false_alarm_rate": TARGET, "sets": args.sets, "per_set": args.per_set,
                   "held_out": args.held_out, "base": "the run's PEDM (models/PEDM.safetensors)"},
        "seeds": {"calibration": "BenchmarkConfig(seed=0).episode_seed(task, 'recalibration', i)",
                  "held_out": "BenchmarkConfig(seed=0).episode_seed(task, 'recalibration-held-out', i)",
                  "split": 0},
        "policies": {args.task: policy_sha256(args.task)},
        "provenance": provenance(),
        "timing": {**json.loads(timing.read_text()), "judge_s": round(sum(j["seconds"] for j in judged), 1),
                   "judge_load_average": [min(x for j in judged for x in j["load_average"]),
                                          max(x for j in judged for x in j["load_average"])]},
        "rows": summary,
    }
    Path(args.out).write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps([{k: v for k, v in r.items() if k != "alarms"} for r in summary], indent=1))


if __name__ == "__main__":
    main()
