"""The benchmark end to end: collect every condition's episodes, fit and score every detector, write the reports.

Phase 1 runs one job per (task, condition) and phase 2 one job per (task, fit key) (see
:mod:`torchrl_ood.benchmark.jobs`), both through :func:`~torchrl_ood.benchmark.runner.run_jobs`; then the
tables and plots are rebuilt from all cells in the run directory. A rerun with the same directory recomputes
nothing that is stored; it may add tasks, scenarios, detectors or magnitudes, but not change what the stored
episodes and fits depend on.

Example:
    >>> import tempfile
    >>> from torchrl_ood.benchmark.config import BenchmarkConfig
    >>> cfg = BenchmarkConfig(tasks=["cartpole"], scenarios=["force"], severities=["severe"], episodes=2,
    ...                       nominal_episodes=3, policy="random", detectors=["PEDM"],
    ...                       pedm={"hidden": [16], "max_epochs": 1, "particles": 8})
    >>> summary = run_benchmark(cfg, tempfile.mkdtemp(), progress=False)
    >>> summary["cells_computed"], sorted(summary["tables"])[:2]
    (2, ['alarms', 'table2_severe'])
"""
from __future__ import annotations

import datetime
import json
import os
import time
from pathlib import Path

from torchrl_ood.benchmark.config import BenchmarkConfig
from torchrl_ood.benchmark.episodes import conditions, policy_fingerprint
from torchrl_ood.benchmark.jobs import collect_job, fit_score_job
from torchrl_ood.benchmark.plots import all_plots
from torchrl_ood.benchmark.registry import get_detector_spec
from torchrl_ood.benchmark.runner import run_jobs
from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.benchmark.tables import all_tables
from torchrl_ood.monitor import calibration_episodes_needed
from torchrl_ood.provenance import provenance

#: config fields the stored episodes, fits and thresholds depend on: a rerun in the same directory must keep them
PINNED_FIELDS = ("episodes", "nominal_episodes", "validation_fraction", "policy", "seed", "pedm", "params", "k",
                 "collect_batch")


def check_compatible(store: RunStore, config: BenchmarkConfig) -> None:
    """Raise ``ValueError`` if ``store`` holds a run whose pinned fields differ from ``config``'s."""
    previous = store.read_json("config.json")
    if previous is None:
        return
    now = json.loads(config.to_json())
    changed = [f for f in PINNED_FIELDS if previous.get(f) != now[f]]
    if changed:
        raise ValueError(f"{store.root} holds a run with different {', '.join(changed)} "
                         f"({', '.join(f'{f}={previous.get(f)!r}' for f in changed)}); use another --out")


def check_policies(store: RunStore, config: BenchmarkConfig) -> None:
    """Raise ``ValueError`` if a task's stored episodes were run by another policy than ``config.policy`` is now
    (a re-shipped policy): new episodes would otherwise be scored beside old ones without notice."""
    for task in config.tasks:
        current = policy_fingerprint(task, config.policy)
        for record in sorted((store.root / "episodes" / task).glob("*.policy.json")):
            stored = json.loads(record.read_text())["sha256"]
            if stored != current:
                raise ValueError(f"{store.root}: the stored {task} episodes ({record.name}) were collected by the "
                                 f"policy with SHA-256 {stored[:12]}…, but the {config.policy!r} policy is now "
                                 f"{current[:12]}…; use another --out, or delete {task}'s episodes, models and "
                                 "cells there to recollect")


def write_reports(root: str | Path) -> dict:
    """Rebuild ``tables/*.csv``, ``tables/*.md``, ``tables.md`` and ``plots/*.png`` from the stored cells."""
    store = RunStore(root)
    cells = store.cells()
    tables = all_tables(cells)
    for stem, table in tables.items():
        (store.root / "tables").mkdir(parents=True, exist_ok=True)
        (store.root / "tables" / f"{stem}.csv").write_text(table.csv())
        (store.root / "tables" / f"{stem}.md").write_text(table.markdown() + "\n")
    (store.root / "tables.md").write_text("\n\n".join(t.markdown() for t in tables.values()) + "\n")
    artifacts = {p.stem: json.loads(p.read_text()) for p in sorted((store.root / "artifacts").glob("fig1-*.json"))}
    plots = all_plots(cells, artifacts, store.root / "plots")
    return {"tables": tables, "plots": plots}


def check_calibration(config: BenchmarkConfig) -> None:
    """Raise ``ValueError``, before anything runs, if a calibrated alarm is asked for without enough
    ``calibration_episodes`` for the config's per-episode false-alarm rate."""
    alarms = [name for name in config.detectors if get_detector_spec(name).calibrated is not None]
    needed = calibration_episodes_needed(config.false_alarm_rate)
    if alarms and config.calibration_episodes < needed:
        raise ValueError(f"the calibrated alarms {', '.join(alarms)} need at least {needed} nominal calibration "
                         f"episodes at a "
                         f"false-alarm rate of {config.false_alarm_rate:g} per episode "
                         f"(--calibration-episodes), got {config.calibration_episodes}")


def run_benchmark(config: BenchmarkConfig, out: str | Path, workers: int = 1, ray_address: str | None = None,
                  progress: bool = True) -> dict:
    """Run (or resume) the benchmark into ``out``; returns cells computed, wall times and the report paths."""
    fit_keys = list(dict.fromkeys(get_detector_spec(name).fit_key for name in config.detectors))  # names checked
    check_calibration(config)
    store = RunStore(out)
    check_compatible(store, config)
    check_policies(store, config)
    store.write_json("config.json", json.loads(config.to_json()))
    config_json = config.to_json()
    made_with = provenance()
    started, started_utc = time.perf_counter(), datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    collect = [(config_json, str(store.root), task, condition) for task in config.tasks
               for condition in conditions(config, task) if not store.has_episodes(task, condition)]
    run_jobs(collect_job, collect, workers, ray_address, desc="collect episodes", progress=progress)
    collected = time.perf_counter()
    fits = [(config_json, str(store.root), task, key) for key in fit_keys for task in config.tasks]
    results = run_jobs(fit_score_job, fits, workers, ray_address, desc="fit + score", progress=progress)
    scored = time.perf_counter()
    reports = write_reports(store.root)
    timing = {"started_utc": started_utc, "collect_s": collected - started, "fit_score_s": scored - collected,
              "report_s": time.perf_counter() - scored, "total_s": time.perf_counter() - started,
              "collect_jobs": len(collect), "fit_jobs": len(fits), "workers": workers, "ray_address": ray_address,
              "machine": made_with["machine"], "versions": made_with["versions"],
              "load_average_start": made_with["load_average"],
              "load_average_end": [round(x, 2) for x in os.getloadavg()]}
    computed = sum(r["computed"] for r in results)
    with open(store.root / "timing.jsonl", "a") as f:
        f.write(json.dumps({**timing, "cells_computed": computed}) + "\n")
    return {"cells_computed": computed, "timing": timing, **reports}
