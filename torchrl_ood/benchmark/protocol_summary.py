"""The full protocol measured against its aims, from the committed records: package-default PEDM's severe AUROC
beside the paper's, the project's monitor beside KNN+ (the paper's strongest baseline) and beside the other
calibrated alarms, and each task's wall time, summed over the runs its record holds.

A renderer for ``docs-pages`` (:func:`render_protocol_summary`); the figures it states are computed here from the
records' rows and runs, never typed.

Example:
    >>> rows = [dict(task="t", detector=d, scenario="force", severity="severe", magnitude=None, auroc=a)
    ...         for d, a in (("PEDM", 0.9), ("KNN+", 0.8))]
    >>> rows.append(dict(kind="alarm", task="t", detector="monitor", scenario="force", severity="severe",
    ...                  magnitude=None, auroc=0.95, detected=0.9))
    >>> monitor_against_knn(rows)
    'the monitor ≥ KNN+ on severe mean AUROC: met on all 1 tasks (t (0.95 against 0.80))'
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from torchrl_ood.benchmark import paper
from torchrl_ood.benchmark.export import read_rows
from torchrl_ood.benchmark.registry import ALARMS
from torchrl_ood.envs.scenarios import SEMANTIC_SCENARIOS

#: a run counts as quiet when no load average it recorded (1, 5 and 15 min, at start and end) exceeds the cores
QUIET_LOAD = 2.0
AIM_HOURS = 3.0


def _severe_mean(rows, task, detector, kind=None, key="auroc"):
    values = [r[key] for r in rows if r["task"] == task and r["detector"] == detector and r.get("kind") == kind
              and r["severity"] == "severe" and r.get("magnitude") is None and r["scenario"] in SEMANTIC_SCENARIOS]
    return float(np.mean(values)) if values else None


def _line(aim: str, met: list[str], missed: list[str]) -> str:
    total, shown = len(met) + len(missed), f" ({', '.join(met)})" if met else ""
    if not missed:
        return f"{aim}: met on all {total} tasks{shown}"
    return f"{aim}: met on {len(met)} of {total} tasks{shown}; missed on {', '.join(missed)}"


def pedm_against_paper(rows: list[dict]) -> str:
    """Package-default PEDM's severe mean AUROC (semantic scenarios) against the paper's Table 2, per task that
    the paper has."""
    met, missed = [], []
    for task in dict.fromkeys(r["task"] for r in rows):
        ours, theirs = _severe_mean(rows, task, "PEDM"), paper.paper_auroc(task, "PEDM", "severe")
        if ours is None or theirs is None:
            continue
        if round(ours, 2) >= theirs:
            met.append(f"{task} {ours:.2f} against {theirs:.2f}")
        else:
            missed.append(f"{task} {ours:.2f} against {theirs:.2f}, {ours - theirs:+.2f}")
    return _line("package-default PEDM severe AUROC ≥ the paper's", met, missed)


def monitor_against_knn(rows: list[dict]) -> str:
    """The monitor's severe mean AUROC (calibrated-alarm rows) against KNN+'s (the paper's rows), per task."""
    met, missed = [], []
    for task in dict.fromkeys(r["task"] for r in rows):
        ours, knn = _severe_mean(rows, task, "monitor", "alarm"), _severe_mean(rows, task, "KNN+")
        if ours is None or knn is None:
            continue
        (met if ours >= knn else missed).append(f"{task} ({ours:.2f} against {knn:.2f})")
    return _line("the monitor ≥ KNN+ on severe mean AUROC", met, missed)


def monitor_first_detected(rows: list[dict]) -> str:
    """Whether the monitor has the highest mean detected share over the severe semantic cells among the calibrated
    alarms, per task."""
    met, missed = [], []
    for task in dict.fromkeys(r["task"] for r in rows):
        shares = {d: _severe_mean(rows, task, d, "alarm", "detected") for d in ALARMS}
        if shares["monitor"] is None:
            continue
        best = max(shares, key=lambda d: -1 if shares[d] is None else shares[d])
        text = ", ".join(f"{d} {100 * s:.0f} %" for d, s in shares.items() if s is not None)
        (met if best == "monitor" else missed).append(f"{task} ({text})")
    return _line("the monitor first in detected share at the calibrated budget", met, missed)


def task_timing(record: dict) -> dict:
    """One task's wall time summed over its record's runs, and the highest load average any of them recorded."""
    runs = record.get("runs", [])
    loads = [x for r in runs for x in (*(r.get("load_average_start") or ()), *(r.get("load_average_end") or ()))]
    return {"runs": len(runs), "collect_s": sum(r.get("collect_s") or 0 for r in runs),
            "fit_score_s": sum(r.get("fit_score_s") or 0 for r in runs),
            "total_s": sum(r.get("total_s") or 0 for r in runs), "max_load": max(loads) if loads else None,
            "workers": sorted({r.get("workers", 1) for r in runs}),
            "load_recorded": all(r.get("load_average_start") for r in runs) and bool(runs)}


def render_protocol_summary(data: dict) -> str:
    """The aims' lines and the wall-time table for ``data["tasks"]``, with ``data["notes"]`` per task; the time aim
    sums the tasks of ``data["config"]["aim_tasks"]`` (the issue's five; default: every task)."""
    rows = read_rows(data["_data_dir"], data["tasks"])
    lines = [f"- {text}" for text in (pedm_against_paper(rows), monitor_against_knn(rows),
                                      monitor_first_detected(rows))]
    aim_tasks = data.get("config", {}).get("aim_tasks") or data["tasks"]
    table = ["| task | in the time aim | runs | worker processes | collection s | fit + score s | total s | "
             "highest load seen | |", "|---|---|---|---|---|---|---|---|---|"]
    total, quiet = 0.0, True
    for task in data["tasks"]:
        t = task_timing(json.loads((Path(data["_data_dir"]) / "benchmark" / f"{task}.json").read_text()))
        if task in aim_tasks:
            total += t["total_s"]
            quiet &= t["load_recorded"] and t["max_load"] <= QUIET_LOAD
        load = f"{t['max_load']:.2f}" if t["load_recorded"] else "not recorded"
        table.append(f"| {task} | {'yes' if task in aim_tasks else 'no'} | {t['runs']} | "
                     f"{', '.join(map(str, t['workers']))} | {t['collect_s']:.0f} | "
                     f"{t['fit_score_s']:.0f} | {t['total_s']:.0f} | {load} | {data.get('notes', {}).get(task, '')} |")
    verdict = "met" if quiet and total <= AIM_HOURS * 3600 else (
        "missed" if quiet else f"not a quiet-machine figure (a load above {QUIET_LOAD:g} or unrecorded)")
    lines.append(f"- the {len(aim_tasks)} tasks' full protocol ({', '.join(aim_tasks)}) ≤ {AIM_HOURS:g} h of wall "
                 f"time in sum on a quiet 2-core machine: {total / 3600:.1f} h in sum, {verdict}")
    return "\n".join(lines) + "\n\n" + "\n".join(table) + (
        f"\n\n*Generated from `docs/data/{data['_name']}.json` and the records it names ({data['machine']}, "
        f"{data['date']}): each record's runs (`runs`: one per invocation of the run, its phases' wall time, its "
        "worker processes and the load at its start and end) summed.*")
