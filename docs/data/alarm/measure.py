"""Measure ResidualDetector (fit_monitor) against PEDM per-step and PEDM + CUSUM at one per-episode budget.

usage: measure.py ROOT OUT.json TASK/POLICY [TASK/POLICY ...]

ROOT holds the episodes written by ``docs/data/alarm/collect.py`` (ROOT/episodes/TASK/POLICY/CONDITION.pt) and caches
fitted PEDMs (ROOT/models) and per-(task, policy) results (ROOT/results, so a rerun resumes). For each (task,
policy): PEDM is fitted on ``nominal-train`` (the task's paper network, 200 epochs, seed 0); the 40 ``nominal-cal``
episodes are split by :func:`torchrl_ood.monitor.split_calibration` into standardisation / threshold halves, used
alike by the three detectors; the 40 ``nominal-test`` episodes give the held-out false alarms (Clopper-Pearson 95 %
interval); each perturbed cell gives (:func:`torchrl_ood.evaluation.cell_row`) detected share (first alarm at or after the onset), median delay over the
detected episodes, pre-onset alarm share and the pooled AUROC of the cell's steps (pre-onset steps negative).
"""
import datetime
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
import torch  # noqa: E402

from torchrl_ood import PEDM, SequentialDetector, fit_monitor  # noqa: E402
from torchrl_ood.envs import get_task  # noqa: E402
from torchrl_ood.evaluation import cell_row, false_alarm_row  # noqa: E402
from torchrl_ood.monitor import split_calibration  # noqa: E402
from torchrl_ood.provenance import provenance  # noqa: E402

torch.set_num_threads(1)
RATE, EPOCHS = 0.05, 200
SUITE = ("cartpole", "dm-cartpole", "halfcheetah", "pusher", "reacher")


def detectors(pedm, cal):
    std, thr = split_calibration(cal, RATE, seed=0)
    return {
        "Residual": fit_monitor(None, cal, RATE, base=pedm, seed=0),
        "PEDM per-step": SequentialDetector(pedm, statistic="window", window=1).fit(std).calibrate(thr, target=RATE),
        "PEDM + CUSUM": SequentialDetector(pedm, statistic="cusum", standardise="step").fit(std).calibrate(
            thr, target=RATE),
    }


def measure(root: Path, task: str, policy: str) -> dict:
    cache = root / "results" / f"{task}-{policy}.json"
    if cache.exists():
        return json.loads(cache.read_text())
    d = root / "episodes" / task / policy
    load = lambda name: torch.load(d / f"{name}.pt", weights_only=False)  # noqa: E731
    model = root / "models" / f"{task}-{policy}-e{EPOCHS}.pt"
    model.parent.mkdir(parents=True, exist_ok=True)
    started = time.time()
    if model.exists():
        pedm = PEDM.load(model)
    else:
        pedm = PEDM.fit(load("nominal-train"), seed=0, progress=False, max_epochs=EPOCHS, **get_task(task).pedm_kwargs())
        pedm.save(model)
    test = load("nominal-test")
    rows = []
    for name, det in detectors(pedm, load("nominal-cal")).items():
        rows.append({"task": task, "policy": policy, "detector": name, "cell": "nominal",
                     **false_alarm_row(det, test)})
        for path in sorted(d.glob("*.pt")):
            if path.stem.startswith("nominal"):
                continue
            scenario, _, severity = path.stem.rpartition("-") if not path.stem.startswith("custom") else (
                path.stem, "", "severe")
            rows.append({"task": task, "policy": policy, "detector": name, "cell": path.stem, "scenario": scenario,
                         "severity": severity, **cell_row(det, load(path.stem))})
    result = {"task": task, "policy": policy, "rows": rows, "seconds": round(time.time() - started)}
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(result))
    print(f"{task}/{policy}: {len(rows)} rows in {result['seconds']} s", flush=True)
    return result


def main(root, out, pairs):
    root = Path(root)
    results = [measure(root, *pair.split("/")) for pair in pairs]
    policies = {}
    for task in sorted({r["task"] for r in results}):
        path = Path(__file__).resolve().parents[2] / "trainers" / "policies" / f"{task}.safetensors"
        if path.exists():
            import hashlib
            policies[task] = hashlib.sha256(path.read_bytes()).hexdigest()
    data = {
        "command": "python docs/data/alarm/collect.py TASK POLICY (episodes) && python docs/data/alarm/measure.py "
                   "/work/runs/alarm docs/data/alarm.json " + " ".join(pairs),
        "machine": "2-core shared CPU (about 9 concurrent users), 1 torch thread",
        "provenance": provenance(),
        "date": datetime.date.today().isoformat(),
        "config": {"false_alarm_rate": RATE, "pedm_max_epochs": EPOCHS, "nominal_train": 20, "nominal_calibration": 40,
                   "nominal_test": 40, "severe_episodes": 20, "minor_episodes": 10,
                   "held_out_faults": {"weak_actuator": "ActionFactor 0.5", "heavy_body": "BodyMassFactor 2.0"},
                   "policies": {"shipped": "the task's shipped TD3 actor", "noisy": "shipped + N(0, 0.3 half-range)",
                                "random": "uniform random actions", "slow": "uniform random, low-pass 0.9"}},
        "seeds": "episode seed = crc32('alarm/TASK/POLICY/CONDITION/INDEX'); PEDM seed 0; split seed 0",
        "policies": policies,
        "renderer": "torchrl_ood.apps.alarm_report:render",
        "suite": list(SUITE),
        "rows": [row for r in results for row in r["rows"]],
    }
    Path(out).write_text(json.dumps(data, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
