"""The v4 candidate (fit_monitor's statistics less the MEWMA) on the suite: its calibrated-alarm cells beside the
default's, from the same stored full-protocol episodes and PEDMs.

usage: v4_candidate.py DATA_DIR V4_EXPORTS TASK [TASK ...]

V4_EXPORTS/TASK/benchmark/TASK.json are exports of each task's full-protocol run after its ``monitor`` cells were
recomputed with ``statistics=("step", "magnitude", "motion", "action")`` (the run's default cells moved aside and
restored afterwards: ``docs/data/benchmark/v4_suite.sh``); DATA_DIR/benchmark/TASK.json are the committed records (the
default, v3). Writes DATA_DIR/suite-v4-candidate.json, rendered into docs/design.md by ``torchrl-ood docs-pages``.
"""
import datetime
import json
import sys
from pathlib import Path

KEYS = ("detected", "median_delay", "auroc", "false_alarms", "episodes")


def alarm_rows(record: dict) -> dict:
    return {r["condition"]: r for r in record["rows"] if r["detector"] == "monitor" and r.get("kind") == "alarm"
            and "@" not in r["condition"]}


def main(data: str, exports: str, tasks: list[str]) -> None:
    data, rows, runs = Path(data), [], {}
    for task in tasks:
        default = json.loads((data / "benchmark" / f"{task}.json").read_text())
        candidate = json.loads((Path(exports) / task / "benchmark" / f"{task}.json").read_text())
        old, new = alarm_rows(default), alarm_rows(candidate)
        for condition in sorted(new):
            rows.append({"task": task, "condition": condition,
                         "v3": {k: old[condition].get(k) for k in KEYS}, "v4": {k: new[condition].get(k) for k in KEYS}})
        runs[task] = {k: candidate["runs"][-1].get(k) for k in ("total_s", "load_average_start", "load_average_end")}
    out = {"command": f"bash docs/data/benchmark/v4_suite.sh (the monitor's alarm cells of each task recomputed at "
                      f"100 calibration episodes with the v4 statistics), then python docs/data/benchmark/v4_candidate.py "
                      f"{data} {exports} {' '.join(tasks)}",
           "machine": "AMD EPYC, 2 cores, 1 torch thread (each run's load in timing)", "date": str(datetime.date.today()),
           "config": {"false_alarm_rate": 0.05, "calibration_episodes": 100, "episodes_per_cell": 100,
                      "v3": "fit_monitor's default statistics", "v4": ["step", "magnitude", "motion", "action"]},
           "seeds": "the records' (the same stored episodes, PEDMs and calibration split for both)",
           "policies": {t: json.loads((data / "benchmark" / f"{t}.json").read_text())["policy_sha256"] for t in tasks},
           "renderer": "torchrl_ood.benchmark.report:render_candidate", "provenance": candidate["provenance"],
           "timing": runs, "rows": rows}
    (data / "suite-v4-candidate.json").write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
