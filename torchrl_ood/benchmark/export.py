"""Benchmark results as committed data: a run's cells compacted into ``docs/data/benchmark/TASK.json``.

One file per task holds the run's config (that of its last invocation, with ``detectors`` every detector that has
cells) and its SHA-256, the policy's SHA-256, the env seeds, the SHA-256 and the step count of the stored episodes
of every condition, one row per (condition, detector) with every metric of the tables (the ROC curve thinned to
``ROC_KEEP`` points) and, where the run has them, the visibility oracle's rows
(:mod:`torchrl_ood.benchmark.visibility`) and the Fig. 1 artifact (``fig1``: :func:`compact_artifact`), ``runs``:
each invocation's wall time per phase, load averages, machine and versions (``timing.jsonl`` of the run
directory), and their ``provenance``. Stored episodes stay out of git: the hashes let a test recollect a cell from
its seeds and check it (``tests/test_benchmark_data.py``). The results pages render from these files
(:mod:`torchrl_ood.benchmark.report`, :mod:`torchrl_ood.apps.paper_figures`).

Example:
    >>> episodes_sha256(TensorDict({"observation": torch.zeros(2, 3)}, [2]))[:12]
    '46d072fd319b'
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.benchmark.visibility import visibility_rows

ROC_KEEP = 21
FIG1_KEEP = 50  # particle traces of the Fig. 1 artifact kept in a record
FIG1_TASK = "pusher"  # the paper's Fig. 1 task: the only record that keeps the artifact (dead weight elsewhere)
_DROP = ("config", "seeds", "policy_sha256", "params", "fit_key")


def episodes_sha256(data: TensorDictBase) -> str:
    """SHA-256 over every leaf of ``data`` (keys sorted, float32 / int64 / bool bytes): equal episodes, equal hash."""
    h = hashlib.sha256()
    for key in sorted(data.keys(True, True), key=str):
        value = data.get(key)
        h.update(str(key).encode())
        h.update(value.contiguous().numpy().tobytes())
    return h.hexdigest()


def episode_lengths(data: TensorDictBase) -> list[int]:
    """The length of each episode of a stored flat batch (``("collector", "traj_ids")``), in order.

    Example:
        >>> episode_lengths(TensorDict({("collector", "traj_ids"): torch.tensor([0, 0, 1])}, [3]))
        [2, 1]
    """
    _, counts = torch.unique_consecutive(data["collector", "traj_ids"], return_counts=True)
    return counts.tolist()


def _spread(n: int, keep: int) -> list[int]:
    """At most ``keep`` indices of ``range(n)``, evenly spread, first and last included."""
    return np.unique(np.linspace(0, n - 1, min(n, keep)).round().astype(int)).tolist()

def _thin_roc(roc: dict) -> dict:
    if len(roc.get("fpr", [])) <= ROC_KEEP:
        return roc
    keep = _spread(len(roc["fpr"]), ROC_KEEP)
    return {axis: [roc[axis][i] for i in keep] for axis in ("fpr", "tpr")}


def compact_artifact(artifact: dict) -> dict:
    """A run's Fig. 1 artifact (``artifacts/fig1-TASK.json``) with ``FIG1_KEEP`` of its particle traces, evenly
    spread over the ensemble's members, and every error to 3 significant digits.

    Example:
        >>> art = {"task": "t", "onset": 1, "particles": [[0.123456, 1.0]] * 80, "score": [0.123456, 1.0]}
        >>> small = compact_artifact(art)
        >>> len(small["particles"]), small["score"]
        (50, [0.123, 1.0])
    """
    def digits(values):
        return [float(f"{v:.3g}") for v in values]
    traces = artifact["particles"]
    return {**artifact, "particles": [digits(traces[i]) for i in _spread(len(traces), FIG1_KEEP)],
            "score": digits(artifact["score"])}


def compact_row(cell: dict) -> dict:
    """A stored cell without what every row of its task shares (config, seeds, policy hash), ROC thinned."""
    row = {k: v for k, v in cell.items() if k not in _DROP}
    if "roc" in row:
        row["roc"] = _thin_roc(row["roc"])
    return row


def run_provenance(runs: list[dict]) -> dict:
    """A record's ``provenance`` from its runs (``timing.jsonl``): their machine and versions, and every load seen.

    Example:
        >>> run = {"machine": {"cpu": "x"}, "versions": {"torch": "2"}, "load_average_start": [1.0],
        ...        "load_average_end": [2.0]}
        >>> run_provenance([run, run])["load_average"]
        [1.0, 2.0, 1.0, 2.0]
    """
    made = [r for r in runs if "machine" in r]
    if not made:
        return {"machine": None, "versions": None, "load_average": None, "note": "no run recorded its machine"}
    machines = {json.dumps(r["machine"], sort_keys=True) for r in made}
    versions = {json.dumps(r["versions"], sort_keys=True) for r in made}
    info = {"machine": made[0]["machine"], "versions": made[0]["versions"],
            "load_average": [x for r in made for x in (*r["load_average_start"], *r["load_average_end"])]}
    if len(machines) > 1 or len(versions) > 1:
        info["note"] = f"resumed on {len(machines)} machines / {len(versions)} version sets: see runs"
    return info


def export_task(store: RunStore, task: str) -> dict:
    """The committed record of ``task``'s cells in ``store`` (see the module docstring)."""
    cells = [c for c in store.cells() if c["task"] == task]
    if not cells:
        raise ValueError(f"{store.root} has no finished cells of task {task!r}")
    names = {c["detector"] for c in cells}
    config = {**(store.read_json("config.json") or cells[-1]["config"]),
              "detectors": list(dict.fromkeys(d for c in cells for d in c["config"]["detectors"] if d in names))}
    alarms = any(c.get("kind") == "alarm" for c in cells)
    conditions = sorted({c["condition"] for c in cells} | {"nominal-fit"} | ({"nominal-cal"} if alarms else set()))
    episodes = {}
    for condition in conditions:
        data, seeds = store.read_episodes(task, condition)
        episodes[condition] = {"seeds": seeds, "sha256": episodes_sha256(data), "steps": episode_lengths(data)}
    artifact = store.read_json(f"artifacts/fig1-{task}.json")
    return {
        "task": task,
        **({"fig1": compact_artifact(artifact)} if artifact and task == FIG1_TASK else {}),
        "config": config,
        "config_sha256": hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest(),
        "policy_sha256": cells[0]["policy_sha256"],
        "episodes": episodes,
        "rows": [compact_row(c) for c in cells] + visibility_rows(store, task),
        "runs": store.runs(),
        "provenance": run_provenance(store.runs()),
    }


def export_run(root: str | Path, data_dir: str | Path) -> list[Path]:
    """Write ``data_dir/benchmark/TASK.json`` for every task with finished cells in the run at ``root``."""
    store = RunStore(root)
    out = Path(data_dir) / "benchmark"
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for task in sorted({c["task"] for c in store.cells()}):
        path = out / f"{task}.json"
        path.write_text(json.dumps(export_task(store, task), indent=1, sort_keys=True) + "\n")
        written.append(path)
    return written


def read_rows(data_dir: str | Path, tasks: list[str]) -> list[dict]:
    """The rows of the committed tasks, each with its task's ``policy_sha256`` (what the tables read)."""
    rows = []
    for task in tasks:
        record = json.loads((Path(data_dir) / "benchmark" / f"{task}.json").read_text())
        rows += [{**row, "policy_sha256": record["policy_sha256"]} for row in record["rows"]]
    return rows
