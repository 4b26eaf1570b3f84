"""``torchrl-ood benchmark``: the paper's evaluation protocol over tasks x scenarios x detectors.

Example:
    $ torchrl-ood benchmark --tasks cartpole --episodes 10 --nominal-episodes 20 --workers 2 --out runs/bench
    $ torchrl-ood benchmark --config runs/bench/config.json --out runs/bench-again   # reproduce a run
    $ torchrl-ood benchmark --out runs/bench --visibility 5                            # the oracle per cell
    $ torchrl-ood benchmark --out runs/bench --export docs/data                        # commit its results
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from torchrl_ood.benchmark.config import DEFAULT_DETECTORS, BenchmarkConfig
from torchrl_ood.benchmark.export import export_run
from torchrl_ood.benchmark.protocol import run_benchmark, write_reports
from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.benchmark.visibility import run_visibility
from torchrl_ood.envs.scenarios import SEMANTIC_SCENARIOS, SENSOR_SCENARIOS, SEVERITIES
from torchrl_ood.trainers import shipped_tasks


def runnable_tasks(tasks: list[str] | None, policy: str) -> list[str]:
    """``tasks`` (default: every task with a shipped policy), minus those lacking one when ``policy="shipped"``.

    Example:
        >>> runnable_tasks(["cartpole"], "random")
        ['cartpole']
    """
    shipped = shipped_tasks()
    tasks = list(tasks or shipped)
    if policy != "shipped":
        return tasks
    missing = [t for t in tasks if t not in shipped]
    if missing:
        print(f"skipping {', '.join(missing)}: no shipped policy (shipped: {', '.join(shipped) or 'none'}); "
              "pass --policy random to run them with random actions")
    return [t for t in tasks if t in shipped]


def _cli(args) -> int:
    torch.set_num_threads(args.threads)
    if args.export:
        for path in export_run(args.out, args.export):
            print(f"wrote {path}")
        return 0
    if args.visibility:
        tasks = args.tasks or RunStore(args.out).read_json("config.json")["tasks"]
        for task in tasks:
            record = run_visibility(args.out, task, args.visibility, verbose=not args.no_progress)
            print(f"{task}: visibility of {len(record['conditions'])} conditions in {args.out}/visibility/{task}.json")
        return 0
    if args.report_only:
        reports = write_reports(args.out)
        print("\n\n".join(t.markdown() for t in reports["tables"].values()))
        return 0
    if args.config:
        config = BenchmarkConfig.from_json(Path(args.config).read_text())
    else:
        tasks = runnable_tasks(args.tasks, args.policy)
        if not tasks:
            print("nothing to run")
            return 1
        pedm = {k: v for k, v in (("hidden", args.pedm_hidden), ("max_epochs", args.pedm_max_epochs),
                                  ("particles", args.pedm_particles)) if v is not None}
        config = BenchmarkConfig(tasks=tasks, scenarios=args.scenarios, severities=args.severities,
                                 detectors=args.detectors, episodes=args.episodes,
                                 nominal_episodes=args.nominal_episodes, magnitudes=args.magnitudes,
                                 policy=args.policy, seed=args.seed, pedm=pedm, params=json.loads(args.detector_params),
                                 calibration_episodes=args.calibration_episodes,
                                 false_alarm_rate=args.false_alarm_rate)
    started = time.perf_counter()
    summary = run_benchmark(config, args.out, args.workers, args.ray_address, progress=not args.no_progress)
    tables = summary["tables"]
    for stem in ("table2_severe", "alarms", "calibrated_alarms"):
        if stem in tables:
            print(tables[stem].markdown() + "\n")
    print(f"{summary['cells_computed']} cells computed in {time.perf_counter() - started:.0f} s "
          f"({args.workers} worker(s){', Ray ' + args.ray_address if args.ray_address else ''}); "
          f"tables: {args.out}/tables.md, plots: {args.out}/plots/")
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("benchmark", help="the paper's evaluation protocol: Tables 1-5 and Figs 1-4",
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=None, help="default: every task with a shipped policy")
    p.add_argument("--scenarios", nargs="+", default=list(SEMANTIC_SCENARIOS + SENSOR_SCENARIOS))
    p.add_argument("--severities", nargs="+", default=list(SEVERITIES), choices=list(SEVERITIES))
    p.add_argument("--detectors", nargs="+", default=list(DEFAULT_DETECTORS),
                   help="registry names (torchrl_ood.benchmark.registry)")
    p.add_argument("--episodes", type=int, default=10, help="perturbed episodes per scenario (paper: 100)")
    p.add_argument("--nominal-episodes", type=int, default=20, help="nominal episodes to fit on (paper: 50)")
    p.add_argument("--calibration-episodes", type=int, default=0,
                   help="nominal episodes the calibrated alarms (monitor, 'PEDM per-step', 'PEDM + CUSUM') "
                        "standardise and calibrate on, apart from the fit and test episodes (40 for a 5 %% budget)")
    p.add_argument("--false-alarm-rate", type=float, default=0.05,
                   help="the calibrated alarms' per-episode false-alarm budget")
    p.add_argument("--magnitudes", nargs="*", type=float, default=[],
                   help="force magnitudes (x the severe force) for Fig. 4, e.g. 0 0.1 0.25 0.5 1 1.5")
    p.add_argument("--policy", default="shipped", help="'shipped', 'random' or a policy file")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pedm-hidden", nargs="+", type=int, default=None, help="override the task's PEDM widths")
    p.add_argument("--pedm-max-epochs", type=int, default=None)
    p.add_argument("--pedm-particles", type=int, default=None)
    p.add_argument("--detector-params", default="{}",
                   help='JSON constructor overrides per detector, e.g. \'{"LSTM": {"max_epochs": 20}}\'')
    p.add_argument("--workers", type=int, default=1, help="local processes (1 = in this process)")
    p.add_argument("--ray-address", default=None, help="run the jobs on Ray: an address, or 'local'")
    p.add_argument("--threads", type=int, default=1, help="torch threads in this process")
    p.add_argument("--config", default=None,
                   help="rerun a saved OUT/config.json (the protocol options above are then ignored)")
    p.add_argument("--out", default="runs/benchmark")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--report-only", action="store_true", help="rebuild tables and plots from --out and exit")
    p.add_argument("--visibility", metavar="EPISODES", type=int, default=0,
                   help="run the visibility oracle on the first EPISODES episodes of every scenario cell of --out "
                        "(--tasks, default the run's) and exit; --export then adds it to the records")
    p.add_argument("--export", metavar="DATA_DIR", default=None,
                   help="write the finished cells of --out as DATA_DIR/benchmark/TASK.json (committed result data) "
                        "and exit")
    p.set_defaults(func=_cli)
