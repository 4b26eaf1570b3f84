"""Write docs/data/results-alarms.json: the metadata of the results page's calibrated-alarm block (its rows are the
records'). usage: results_alarms.py DATA_DIR TASK [TASK ...] (the tasks whose records hold alarm rows are kept)."""
import json, sys
from pathlib import Path
data = Path(sys.argv[1])
tasks = [t for t in sys.argv[2:] if any(r.get("kind") == "alarm" for r in json.loads((data / "benchmark" / f"{t}.json").read_text())["rows"])]
records = {t: json.loads((data / "benchmark" / f"{t}.json").read_text()) for t in tasks}
alarm_runs = {t: [r for r in rec["runs"] if r.get("load_average_start")][-1:] for t, rec in records.items()}
out = {
    "renderer": "torchrl_ood.benchmark.report:render_alarms",
    "tasks": tasks,
    "command": "torchrl-ood benchmark --tasks TASK --nominal-episodes 50 --episodes 100 --magnitudes 0 0.05 0.1 0.25 0.5 1 1.5 "
               "--detectors monitor \"PEDM per-step\" \"PEDM + CUSUM\" DEXTER+C --calibration-episodes N (DEXTER+C after the "
               "DEXTER column is fitted) --workers W --out RUN "
               "(on the stored full-protocol run of the task), torchrl-ood benchmark --out RUN --visibility 5, "
               "then torchrl-ood benchmark --out RUN --export docs/data",
    "machine": "AMD EPYC, 2 cores, 1 torch thread, nice 10: W = 2 worker processes alone on the machine for the five "
               "tasks rerun on 2026-12-21, one run per core (W = 1) for hopper and reacher3d; each record's runs carry "
               "their load and workers",
    "date": "2026-12-21",
    "config": {"false_alarm_rate": 0.05, "visibility_episodes": 5,
               "calibration_episodes": {t: rec["config"]["calibration_episodes"] for t, rec in records.items()},
               "records": [f"docs/data/benchmark/{t}.json" for t in tasks]},
    "seeds": {"master": 0, "per_episode": "BenchmarkConfig.episode_seed; listed per condition in each record"},
    "policies": {t: rec["policy_sha256"] for t, rec in records.items()},
    "provenance": {**{k: records[tasks[-1]]["provenance"][k] for k in ("machine", "versions")},
                   "load_average": [x for runs in alarm_runs.values() for r in runs
                                    for x in (*r["load_average_start"], *r["load_average_end"])]},
}
(data / "results-alarms.json").write_text(json.dumps(out, indent=1) + "\n")
print("tasks with alarm rows:", tasks)
