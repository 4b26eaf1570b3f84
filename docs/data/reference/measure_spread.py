"""Measure how far a recollected benchmark record strays from the committed reference, to set the tolerances.

Reruns the reference cell (``docs/data/reference/benchmark/cartpole.json``: cartpole, severe force, GAUSSIAN and
KNN+) from its config on this machine, once as recorded and once with another batch composition
(``collect_batch``), and writes the largest deviation per metric of each against the committed record, and of the
two against each other, to ``docs/data/reference/spread.json`` with the machine and versions. Run on a CPU other
than the one that made the committed record, it measures the spread between machines; the batch composition gives
a stand-in on one machine (on an AMD EPYC it moved the metrics as much as the change of machine did).

    python docs/data/reference/measure_spread.py        # a few minutes on one core
"""
from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

from torchrl_ood.benchmark.config import BenchmarkConfig
from torchrl_ood.benchmark.export import export_task
from torchrl_ood.benchmark.protocol import run_benchmark
from torchrl_ood.benchmark.reproduce import deviations
from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.provenance import provenance

HERE = Path(__file__).resolve().parent
REFERENCE = HERE / "benchmark" / "cartpole.json"


def rerun(config: BenchmarkConfig) -> dict:
    with tempfile.TemporaryDirectory() as root:
        run_benchmark(config, root, progress=False)
        return export_task(RunStore(root), "cartpole")


def main() -> None:
    committed = json.loads(REFERENCE.read_text())
    config = BenchmarkConfig(**committed["config"])
    as_recorded = rerun(config)
    rebatched = rerun(dataclasses.replace(config, collect_batch=3))
    spread = {
        "command": "python docs/data/reference/measure_spread.py",
        "reference": {"file": str(REFERENCE.relative_to(HERE.parents[2])),
                      "made_on": committed.get("provenance", {}).get("machine")},
        "provenance": provenance(),
        "same_seeds": as_recorded["episodes"]["nominal"]["seeds"] == committed["episodes"]["nominal"]["seeds"],
        "steps": {c: e["steps"] for c, e in as_recorded["episodes"].items()},
        "this_machine_vs_reference": deviations(as_recorded, committed),
        "collect_batch_3_vs_reference": deviations(rebatched, committed),
        "collect_batch_3_vs_10_this_machine": deviations(rebatched, as_recorded),
    }
    (HERE / "spread.json").write_text(json.dumps(spread, indent=1, sort_keys=True) + "\n")
    print(json.dumps(spread, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
