"""Candidate monitor statistics measured on the panel's stored episodes and PEDMs (the alarm redesign's tuning).

usage: variants.py RUN_DIR HALF [--set v3|v4] [--export FILE] [ENV ...]

Registers each candidate ``fit_monitor`` configuration of the set (default ``v3``) as a panel detector, measures it on every
stored (env, policy) of RUN_DIR (a ``torchrl-ood panel --out RUN_DIR`` run; nothing is recollected or refitted)
for the faults of HALF (``design``: the only half candidates are chosen on), and prints one summary line per
detector: mean detected share over the (env, policy, fault) cells, the cells below 0.5, the median delay and the
held-out false alarms. ``--export FILE`` writes the summaries as a docs data file (docs/data/alarm-design.json,
rendered into docs/design.md by ``torchrl-ood docs-pages``). The chosen configuration is ``fit_monitor``'s default.

The ``v2`` rows were measured at main d8ff838, before the laws of the episode maxima were cross-fitted (their
stored results are reused; in a fresh RUN_DIR they would be measured with cross-fitted laws); ``v3 crossfit`` is
the v2 default with cross-fitted laws, the default since. ``worst_pair`` is the largest share of held-out nominal
episodes with a false alarm of any one (env, policy): what the cross-fitting was chosen on.

The ``v4`` set was measured on the panel run with 100 calibration episodes per pair (``torchrl-ood panel
--calibration 100``), beside ``monitor`` (the default, v3) and ``monitor v4 (no MEWMA)`` (the v3 statistics less
the MEWMA); each other ``v4`` candidate changes one more thing of that v4 candidate. Its summaries add the mean detected share over
the cells the panel's visibility oracle calls visible (``--visibility FILE``: a panel data file with oracle rows;
default docs/data/panel-100.json), the quantity the alarm issue's aim is stated on.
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
from torchrl_ood.benchmark.panel_detectors import MONITOR_V4, PREVIOUS_MONITOR, register_panel_detector  # noqa: E402
from torchrl_ood.detectors.episode_calibration import EPISODE_RULE  # noqa: E402
from torchrl_ood.detectors.residual import STATISTICS, ResidualDetector  # noqa: E402
from torchrl_ood.monitor import fit_monitor  # noqa: E402
from torchrl_ood.provenance import provenance  # noqa: E402
from torchrl_ood.trainers.loader import policy_sha256  # noqa: E402

torch.set_num_threads(1)
V3 = {
    "v2 all 0.05": dict(statistics=STATISTICS, smoothing=(0.05,)),
    "v2 all 0.1": dict(statistics=STATISTICS, smoothing=(0.1,)),
    "v2 all 0.2+0.03": dict(statistics=STATISTICS, smoothing=(0.2, 0.03)),
    "v2 all 0.3+0.05": dict(statistics=STATISTICS, smoothing=(0.3, 0.05)),
    "v2 all 0.2+0.05+0.01": dict(statistics=STATISTICS, smoothing=(0.2, 0.05, 0.01)),
    "v2 no mewma 0.2+0.03": dict(statistics=("step", "magnitude", "motion", "action"), smoothing=(0.2, 0.03)),
    "v2 no motion 0.2+0.03": dict(statistics=("step", "magnitude", "action", "mewma"), smoothing=(0.2, 0.03)),
    "v2 no step 0.2+0.03": dict(statistics=("magnitude", "motion", "action", "mewma"), smoothing=(0.2, 0.03)),
    "v3 crossfit 0.2+0.03": dict(statistics=STATISTICS, smoothing=(0.2, 0.03)),
}
NO_MEWMA = tuple(s for s in STATISTICS if s != "mewma")
V4 = {  # each: the v4 candidate (NO_MEWMA, smoothing 0.2 + 0.03, clip 3) with one change
    "v4 step motion action": dict(statistics=("step", "motion", "action")),
    "v4 clip 2": dict(clip=2.0),
    "v4 clip 5": dict(clip=5.0),
    "v4 0.1+0.02": dict(smoothing=(0.1, 0.02)),
    "v4 0.3+0.05+0.01": dict(smoothing=(0.3, 0.05, 0.01)),
}
SETS = {"v3": (V3, "v3 crossfit 0.2+0.03", [PREVIOUS_MONITOR, "PEDM per-step", "PEDM + CUSUM", "KNN+"]),
        "v4": (V4, "monitor", ["monitor", MONITOR_V4, "PEDM per-step", "PEDM + CUSUM", "KNN+"])}
for name, options in V3.items():
    register_panel_detector(name, lambda i, o=options: fit_monitor(None, i.calibration, i.rate, base=i.pedm,
                                                                   seed=i.seed, **o))


def _v4(inputs, options: dict) -> ResidualDetector:
    """fit_monitor's detector with ``options`` on the inputs' own standardisation / threshold split (the same
    split as fit_monitor's), so that ``clip`` can change too."""
    detector = ResidualDetector(inputs.pedm, **{"statistics": NO_MEWMA, **options})
    return detector.fit(inputs.standardise).calibrate(inputs.threshold, rule=EPISODE_RULE, target=inputs.rate)


for name, options in V4.items():
    register_panel_detector(name, lambda i, o=options: _v4(i, o))


def summary(rows: list[dict], half: str, visible: set | None = None) -> dict:
    faults = [r for r in rows if r["cell"] != "nominal" and r.get("half") == half and r["detected"] is not None]
    nominal = [r for r in rows if r["cell"] == "nominal"]
    detected = [r["detected"] for r in faults]
    delays = [r["median_delay"] for r in faults if r["median_delay"] is not None]
    alarms = sum(r["false_alarms"] for r in nominal), sum(r["episodes"] for r in nominal)
    worst = max(nominal, key=lambda r: r["false_alarms"] / r["episodes"])
    out = {"cells": len(detected), "mean_detected": sum(detected) / max(len(detected), 1),
           "below_half": sum(d < 0.5 for d in detected), "median_delay": median(delays) if delays else None,
           "false_alarms": alarms,
           "worst_pair": [f"{worst['env']}/{worst['policy']}", worst["false_alarms"], worst["episodes"]]}
    if visible is not None:
        shown = [r["detected"] for r in faults if (r["env"], r["policy"], r["cell"]) in visible]
        out.update(visible_cells=len(shown), visible_mean_detected=sum(shown) / max(len(shown), 1),
                   visible_below_half=sum(d < 0.5 for d in shown))
    return out


def visible_cells(panel_file: str) -> set:
    """The (env, policy, fault) cells a panel data file's oracle rows call visible."""
    panel = json.loads(Path(panel_file).read_text())
    return {(v["env"], v["policy"], v["cell"]) for v in panel["visibility"]
            if v["visibility"] is not None and v["visibility"] >= panel["visibility_threshold"]}


def main(out: str, half: str, envs: list[str], export: str | None = None, candidate_set: str = "v3",
         visibility: str | None = None) -> None:
    candidates, default, references = SETS[candidate_set]
    stored = json.loads((Path(out) / "config.json").read_text())
    pairs = sorted((p.parent.name, p.name) for p in (Path(out) / "models").glob("*/*") if not envs
                   or p.parent.name in envs)
    config = PanelConfig(envs=sorted({e for e, _ in pairs}), **stored)
    halves = split(config.envs, config.faults)
    names = [*references, *candidates]
    visible = visible_cells(visibility) if visibility else None
    rows = []
    for env, policy in pairs:
        faults = [f for f in config.faults if halves[env, f] == half]
        pair_job(config.to_json(), out, env, policy, list(candidates), faults, verbose=True)
        rows += result_rows(out, env, policy, names)
    cells = {}  # compare like with like: the pairs and cells that every detector has measured
    for r in rows:
        cells.setdefault((r["env"], r["policy"], r["cell"]), set()).add(r["detector"])
    common = {k for k, found in cells.items() if found >= set(names)}
    rows = [r for r in rows if (r["env"], r["policy"], r["cell"]) in common]
    summaries = []
    for name in names:
        options = {k: list(v) if isinstance(v, tuple) else [v] for k, v in candidates.get(name, {}).items()}
        s = {"detector": name, "options": options, **summary([r for r in rows if r["detector"] == name], half, visible)}
        summaries.append(s)
        print(f"{name:24s} cells {s['cells']:3d}  mean detected {s['mean_detected']:.3f}  below 0.5: "
              f"{s['below_half']:3d}  median delay {s['median_delay']}  held-out FA {s['false_alarms'][0]}/"
              f"{s['false_alarms'][1]}" + (f"  visible {s['visible_mean_detected']:.3f} below 0.5: "
                                           f"{s['visible_below_half']}" if visible else ""))
    if export:
        flags = ["--set", candidate_set] + (["--visibility", visibility] if visibility else [])
        data = {"command": "python docs/data/panel/variants.py " + " ".join([out, half, *flags, "--export", export,
                                                                              *envs]),
                "machine": "2-core AMD EPYC, 1 torch thread", "date": datetime.date.today().isoformat(),
                "config": {"half": half, **stored, "pairs": len({(e, p) for e, p, _ in common})},
                "seeds": "the panel's (torchrl-ood panel): episode seeds crc32 of (env, policy, condition, index); "
                         "PEDM, split and detector seed 0",
                "policies": {get_env(e).shipped: policy_sha256(get_env(e).shipped) for e, p in pairs if p == "shipped"},
                "renderer": "torchrl_ood.apps.panel_report:render_design_choice", "provenance": provenance(),
                "default": default, "rows": summaries}
        Path(export).write_text(json.dumps(data, indent=1) + "\n")


def _option(args: list[str], flag: str, default: str | None) -> str | None:
    if flag not in args:
        return default
    i = args.index(flag)
    value = args[i + 1]
    del args[i:i + 2]
    return value


if __name__ == "__main__":
    args = sys.argv[1:]
    target, chosen = _option(args, "--export", None), _option(args, "--set", "v3")
    vis = _option(args, "--visibility", "docs/data/panel-100.json" if chosen == "v4" else None)
    main(args[0], args[1], args[2:], target, chosen, vis)
