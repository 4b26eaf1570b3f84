"""Does a larger calibration set fix "ranked well, never alarmed"? One panel pair's monitor refitted on N fresh
nominal calibration episodes (seeds of their own, condition ``nominal-cal-N``) beside the run's 40, measured on the
pair's stored fault episodes (both halves) and its held-out nominal episodes.

usage: more_calibration.py RUN_DIR ENV POLICY [N]   (RUN_DIR: a ``torchrl-ood panel --out`` run; N default 100)

The new episodes are stored under RUN_DIR/episodes/ENV/POLICY/nominal-cal-N.pt (the run's own files are not
touched). Prints one line per fault: detected share at 40 and at N calibration episodes, and the held-out false
alarms of each monitor.
"""
import json
import sys
from pathlib import Path

import torch

from torchrl_ood.benchmark.panel_cells import PanelConfig, _Pair
from torchrl_ood.evaluation import cell_row, false_alarm_row
from torchrl_ood.monitor import fit_monitor

torch.set_num_threads(1)
root, env, policy = sys.argv[1:4]
n = int(sys.argv[4]) if len(sys.argv) > 4 else 100
config = PanelConfig.from_json(Path(root, "config.json").read_text())
pair = _Pair(config, root, env, policy)
pair.collect(f"nominal-cal-{n}", n)
pedm = pair.pedm(pair.load("nominal-train")["data"])
monitors = {size: fit_monitor(None, pair.load(condition)["data"], config.rate, base=pedm, seed=config.seed)
            for size, condition in ((40, "nominal-cal"), (n, f"nominal-cal-{n}"))}
test = pair.load("nominal-test")["data"]
out = {"env": env, "policy": policy, "held_out": {}, "faults": {}}
for size, monitor in monitors.items():
    row = false_alarm_row(monitor, test)
    out["held_out"][size] = f"{row['false_alarms']}/{row['episodes']}"
    print(f"{env}/{policy} {size} calibration episodes: threshold {monitor.threshold_:.2f}, held-out false alarms "
          f"{out['held_out'][size]}", flush=True)
for fault in config.faults:
    stored = pair.load(fault) if (pair.episodes / f"{fault}.pt").exists() else {"data": None}
    if stored["data"] is None:
        continue
    shares = {size: cell_row(monitor, stored["data"])["detected"] for size, monitor in monitors.items()}
    out["faults"][fault] = shares
    print(f"  {fault}: detected {' -> '.join(f'{100 * s:.0f} %' for s in shares.values())}", flush=True)
print(json.dumps(out))
