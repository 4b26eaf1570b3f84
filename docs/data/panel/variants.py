"""Candidate monitor statistics measured on the panel's stored episodes and PEDMs (the alarm redesign's tuning).

usage: variants.py RUN_DIR HALF [--export FILE] [ENV ...]

Registers each candidate ``fit_monitor`` configuration as a panel detector named ``v2 ...``, measures it on every
stored (env, policy) of RUN_DIR (a ``torchrl-ood panel --out RUN_DIR`` run; nothing is recollected or refitted)
for the faults of HALF (``design``: the only half candidates are chosen on), and prints one summary line per
detector: mean detected share over the (env, policy, fault) cells, the cells below 0.5, the median delay and the
held-out false alarms. ``--export FILE`` writes the summaries as a docs data file (docs/data/alarm-design.json,
rendered into docs/design.md by ``torchrl-ood docs-pages``). The chosen configuration is ``fit_monitor``'s default.

The ``v2`` rows were measured at main d8ff838, before the laws of the episode maxima were cross-fitted (their
stored results are reused; in a fresh RUN_DIR they would be measured with cross-fitted laws); ``v3 crossfit`` is
the v2 default with cross-fitted laws, the default since. ``worst_pair`` is the largest share of held-out nominal
episodes with a false alarm of any one (env, policy): what the cross-fitting was chosen on.
"""
import datetime
import json
import os
import sys
from pathlib import Path
from statistics import median

os.environ.setdefault("OMP_NUM_THREADS", "1")
import torch  # noqa: E402

from torchrl_ood.benchmark.panel import get_env, split  # noqa: E402
from torchrl_ood.benchmark.panel_cells import PanelConfig, pair_job, result_rows  # noqa: E402
from torchrl_ood.benchmark.panel_detectors import PREVIOUS_MONITOR, register_panel_detector  # noqa: E402
from torchrl_ood.monitor import fit_monitor  # noqa: E402
from torchrl_ood.provenance import provenance  # noqa: E402
from torchrl_ood.trainers.loader import policy_sha256  # noqa: E402

torch.set_num_threads(1)
CANDIDATES = {
    "v2 all 0.05": dict(smoothing=(0.05,)),
    "v2 all 0.1": dict(smoothing=(0.1,)),
    "v2 all 0.2+0.03": dict(smoothing=(0.2, 0.03)),
    "v2 all 0.3+0.05": dict(smoothing=(0.3, 0.05)),
    "v2 all 0.2+0.05+0.01": dict(smoothing=(0.2, 0.05, 0.01)),
    "v2 no mewma 0.2+0.03": dict(statistics=("step", "magnitude", "motion", "action"), smoothing=(0.2, 0.03)),
    "v2 no motion 0.2+0.03": dict(statistics=("step", "magnitude", "action", "mewma"), smoothing=(0.2, 0.03)),
    "v2 no step 0.2+0.03": dict(statistics=("magnitude", "motion", "action", "mewma"), smoothing=(0.2, 0.03)),
    "v3 crossfit 0.2+0.03": dict(smoothing=(0.2, 0.03)),
}
DEFAULT = "v3 crossfit 0.2+0.03"  # fit_monitor's default: the statistics and smoothing it defaults to
for name, options in CANDIDATES.items():
    register_panel_detector(name, lambda i, o=options: fit_monitor(None, i.calibration, i.rate, base=i.pedm,
                                                                   seed=i.seed, **o))


def summary(rows: list[dict], half: str) -> dict:
    faults = [r for r in rows if r["cell"] != "nominal" and r.get("half") == half and r["detected"] is not None]
    nominal = [r for r in rows if r["cell"] == "nominal"]
    detected = [r["detected"] for r in faults]
    delays = [r["median_delay"] for r in faults if r["median_delay"] is not None]
    alarms = sum(r["false_alarms"] for r in nominal), sum(r["episodes"] for r in nominal)
    worst = max(nominal, key=lambda r: r["false_alarms"] / r["episodes"])
    return {"cells": len(detected), "mean_detected": sum(detected) / max(len(detected), 1),
            "below_half": sum(d < 0.5 for d in detected), "median_delay": median(delays) if delays else None,
            "false_alarms": alarms,
            "worst_pair": [f"{worst['env']}/{worst['policy']}", worst["false_alarms"], worst["episodes"]]}


def main(out: str, half: str, envs: list[str], export: str | None = None) -> None:
    stored = json.loads((Path(out) / "config.json").read_text())
    pairs = sorted((p.parent.name, p.name) for p in (Path(out) / "models").glob("*/*") if not envs
                   or p.parent.name in envs)
    config = PanelConfig(envs=sorted({e for e, _ in pairs}), **stored)
    halves = split(config.envs, config.faults)
    names = [PREVIOUS_MONITOR, "PEDM per-step", "PEDM + CUSUM", "KNN+", *CANDIDATES]
    rows = []
    for env, policy in pairs:
        faults = [f for f in config.faults if halves[env, f] == half]
        pair_job(config.to_json(), out, env, policy, list(CANDIDATES), faults, verbose=True)
        rows += result_rows(out, env, policy, names)
    cells = {}  # compare like with like: the pairs and cells that every detector has measured
    for r in rows:
        cells.setdefault((r["env"], r["policy"], r["cell"]), set()).add(r["detector"])
    common = {k for k, found in cells.items() if found >= set(names)}
    rows = [r for r in rows if (r["env"], r["policy"], r["cell"]) in common]
    summaries = []
    for name in names:
        s = {"detector": name, "options": {k: list(v) for k, v in CANDIDATES.get(name, {}).items()},
             **summary([r for r in rows if r["detector"] == name], half)}
        summaries.append(s)
        print(f"{name:24s} cells {s['cells']:3d}  mean detected {s['mean_detected']:.3f}  below 0.5: "
              f"{s['below_half']:3d}  median delay {s['median_delay']}  held-out FA {s['false_alarms'][0]}/"
              f"{s['false_alarms'][1]}")
    if export:
        data = {"command": "python docs/data/panel/variants.py " + " ".join([out, half, "--export", export, *envs]),
                "machine": "2-core AMD EPYC, 1 torch thread", "date": datetime.date.today().isoformat(),
                "config": {"half": half, **stored, "pairs": len({(e, p) for e, p, _ in common})},
                "seeds": "the panel's (torchrl-ood panel): episode seeds crc32 of (env, policy, condition, index); "
                         "PEDM, split and detector seed 0",
                "policies": {get_env(e).shipped: policy_sha256(get_env(e).shipped) for e, p in pairs if p == "shipped"},
                "renderer": "torchrl_ood.apps.panel_report:render_design_choice", "provenance": provenance(),
                "default": DEFAULT, "rows": summaries}
        Path(export).write_text(json.dumps(data, indent=1) + "\n")


if __name__ == "__main__":
    args = sys.argv[1:]
    target = None
    if "--export" in args:
        i = args.index("--export")
        target = args[i + 1]
        del args[i:i + 2]
    main(args[0], args[1], args[2:], target)
