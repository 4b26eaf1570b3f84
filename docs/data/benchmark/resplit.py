"""Held-out false alarms of the package default monitor under other calibration splits of the same episodes.

usage: resplit.py RUN_DIR TASK N

On a stored full-protocol run with calibrated alarms (``torchrl-ood benchmark ... --calibration-episodes 40``):
fits ``fit_monitor`` on the run's PEDM and its ``nominal-cal`` episodes with split seeds 0..N-1 (seed 0 is the
benchmark's) and prints each split's held-out false alarms on the run's ``nominal`` episodes. A spread across
splits is the calibration's variance; a mean above the budget says the calibration episodes as a whole sit below
the test episodes' upper tail.
"""
import sys

import torch

from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.detectors.base import OODDetector
from torchrl_ood.evaluation import false_alarm_row
from torchrl_ood.monitor import fit_monitor

torch.set_num_threads(1)
root, task, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
store = RunStore(root)
pedm = OODDetector.load(store.model_path(task, "PEDM"))
calibration, _ = store.read_episodes(task, "nominal-cal")
test, _ = store.read_episodes(task, "nominal")
for seed in range(n):
    row = false_alarm_row(fit_monitor(None, calibration, 0.05, base=pedm, seed=seed), test)
    print(f"{task} split seed {seed}: {row['false_alarms']}/{row['episodes']} held-out nominal episodes alarmed "
          f"(95 % interval {100 * row['ci'][0]:.0f}-{100 * row['ci'][1]:.0f} %)", flush=True)
