"""Fit and scoring time of every baseline on HalfCheetah-sized data (45 training + 5 validation episodes × 1000).

The data are random-action rollouts of ``make_env("halfcheetah")`` (the timings depend on the data's size, not
on the policy). For each detector of :data:`~torchrl_ood.detectors.baselines.BASELINES` (at its defaults) it
reports the fit time, the offline scoring rate on ``test_episodes`` × 1000 further transitions, and the online
cost of ``score_step`` for one env (median ms per step, the detector alone), the recurrent models' epochs and
best validation loss (LSTM: MSE of the z-scored change, 1 ≈ predicting its mean; RIQN: quantile-Huber loss),
and the machine's load average
after each detector (other processes on a shared machine slow every figure down). torch and the BLAS / OpenMP
pools of scikit-learn are limited to ``threads``.

Example:
    $ python -m torchrl_ood.apps.bench_baselines --threads 1
    $ python -m torchrl_ood.apps.bench_baselines --names KNN KNN+ --episodes 10 --steps 200
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from threadpoolctl import threadpool_limits

from torchrl_ood.detectors.baselines import BASELINES
from torchrl_ood.envs import make_env


def halfcheetah_episodes(episodes: int, steps: int, seed: int):
    """[episodes, steps] random-action HalfCheetah-v5 transitions."""
    env = make_env("halfcheetah", seed=seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return torch.stack([env.rollout(steps, break_when_any_done=False) for _ in range(episodes)])


def bench_baselines(names=None, episodes: int = 45, validation_episodes: int = 5, test_episodes: int = 10,
                    steps: int = 1000, online_steps: int = 200, threads: int = 1, seed: int = 0,
                    verbose: bool = True) -> list[dict]:
    """Fit each named baseline on ``episodes`` × ``steps`` transitions and time it; returns one dict per detector."""
    names = list(BASELINES) if names is None else list(names)
    unknown = set(names) - set(BASELINES)
    if unknown:
        raise ValueError(f"unknown baselines {sorted(unknown)}; known: {', '.join(BASELINES)}")
    torch.set_num_threads(threads)
    start = time.perf_counter()
    data = halfcheetah_episodes(episodes + validation_episodes + test_episodes, steps, seed)
    train, validation, test = data[:episodes], data[episodes:episodes + validation_episodes], \
        data[episodes + validation_episodes:]
    if verbose:
        print(f"data: {episodes}+{validation_episodes}+{test_episodes} episodes x {steps} steps of HalfCheetah-v5 "
              f"(random actions) in {time.perf_counter() - start:.0f} s; threads={threads}", flush=True)
    rows = []
    with threadpool_limits(threads):
        for name in names:
            detector = BASELINES[name]()
            start = time.perf_counter()
            detector.fit(train, validation=validation)
            fit_s = time.perf_counter() - start
            start = time.perf_counter()
            scores = detector.score(test)
            score_s = time.perf_counter() - start
            obs, act, nxt = test[0]["observation"], test[0]["action"], test[0]["next", "observation"]
            state, step_times = detector.init_state(torch.Size([])), []
            for t in range(min(online_steps, steps)):
                tick = time.perf_counter()
                _, state = detector.score_step(obs[t], act[t], nxt[t], state)
                step_times.append(time.perf_counter() - tick)
            row = {"detector": name, "class": type(detector).__name__, "fit_s": fit_s,
                   "score_transitions_per_s": test.numel() / score_s,
                   "online_ms_per_step": 1e3 * statistics.median(step_times),
                   "epochs": len(getattr(detector, "history_", [])) or None,
                   "validation_loss": getattr(detector, "validation_loss_", None),
                   "test_score_median": float(scores.median()), "load_average": os.getloadavg()[0]}
            rows.append(row)
            if verbose:
                epochs = f", {row['epochs']} epochs, validation loss {row['validation_loss']:.3f}" \
                    if row["epochs"] else ""
                print(f"{name:9s} fit {fit_s:7.1f} s{epochs}; offline {row['score_transitions_per_s']:9.0f} "
                      f"transitions/s; online {row['online_ms_per_step']:6.2f} ms/step (load average "
                      f"{row['load_average']:.1f})", flush=True)
    return rows


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--names", nargs="*", default=None, help="baselines to time (default: all)")
    parser.add_argument("--episodes", type=int, default=45, help="training episodes")
    parser.add_argument("--validation-episodes", type=int, default=5)
    parser.add_argument("--test-episodes", type=int, default=10, help="episodes scored offline")
    parser.add_argument("--steps", type=int, default=1000, help="steps per episode")
    parser.add_argument("--threads", type=int, default=1, help="torch / BLAS / OpenMP threads")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    bench_baselines(args.names, args.episodes, args.validation_episodes, args.test_episodes, args.steps,
                    threads=args.threads, seed=args.seed)


if __name__ == "__main__":
    main()
