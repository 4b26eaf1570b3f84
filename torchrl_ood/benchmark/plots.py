"""Plots shaped like the paper's figures, drawn from result cells (a run's, or a committed record's rows).

- Fig. 1: per-particle prediction error of PEDM over one perturbed episode, injection step marked.
- Fig. 2: ROC of the dynamics-model ablation (single deterministic, single probabilistic, deterministic ensemble,
  probabilistic ensemble) on the severe force scenario (the paper: HalfCheetah).
- Fig. 3: ROC per particle aggregation on the severe action-factor scenario (the paper: Reacher).
- Fig. 4: AUROC per detector and the policy's return over the force magnitude (the paper: Reacher).

Each figure is drawn from a plain-data series (:func:`roc_curves`, :func:`magnitude_sweep`, the Fig. 1 artifact),
so the docs pages can compare the data a figure shows instead of its drawing. A ``.svg`` path is written
deterministically (fixed hash salt, no date) with the caller's ``stamp`` as its description.

Example:
    >>> import tempfile
    >>> cell = {"task": "cartpole", "detector": "PEDM", "condition": "force-severe", "auroc": 0.75,
    ...         "roc": {"fpr": [0, 0.5, 1], "tpr": [0, 1, 1]}}
    >>> curves = roc_curves([cell], {"PEDM": "prob. ensemble"}, "force-severe")
    >>> curves[0]["label"], roc_figure(curves, "ROC", tempfile.mkdtemp() + "/roc.svg", stamp="s1").name
    ('prob. ensemble', 'roc.svg')
"""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from torchrl_ood.envs.scenarios import list_scenarios  # noqa: E402

FIG2_MODELS = {"PEDM-1det": "single deterministic", "PEDM-1prob": "single probabilistic",
               "PEDM-ensdet": "deterministic ensemble", "PEDM": "probabilistic ensemble"}
FIG3_AGGREGATIONS = {"PEDM": "min (PEDM)", "PEDM-mean": "mean", "PEDM-median": "median", "PEDM-max": "max"}
FIG2_CONDITION, FIG3_CONDITION, FIG4_SCENARIO = "force-severe", "action_factor-severe", "force"
TITLES = {1: "Fig. 1 — {task}, {condition}: per-particle error",
          2: "Fig. 2 — {task}, {condition}: ROC per dynamics model",
          3: "Fig. 3 — {task}, {condition}: ROC per aggregation",
          4: "Fig. 4 — {task}: AUROC and return over force magnitude"}
SVG_SALT = "torchrl-ood"
# Fig. 4's detector colours: not the pink, brown and grey of the minor and severe settings and the return (as in the
# paper); PEDM in black
_SWEEP_COLOURS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:olive", "tab:cyan", "gold",
                  "navy", "yellowgreen"]  # the eight baselines and the two peers: no colour twice


def _save(fig, path, stamp: str | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".svg":
        with plt.rc_context({"svg.hashsalt": SVG_SALT, "svg.fonttype": "none"}):
            fig.savefig(path, bbox_inches="tight", metadata={"Date": None, "Description": stamp})
    else:
        fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def particle_figure(artifact: dict, path, stamp: str | None = None) -> Path:
    """Fig. 1 from a ``fig1-TASK.json`` artifact (particle traces, min score, onset)."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for trace in artifact["particles"]:
        ax.plot(trace, color="tab:blue", alpha=0.15, lw=0.7)
    ax.plot(artifact["score"], color="black", lw=1.2, label="min over particles (score)")
    if artifact["onset"] is not None:
        ax.axvline(artifact["onset"], color="tab:red", ls="--", label="injection")
    ax.set_yscale("log")
    ax.set_xlabel("time step")
    ax.set_ylabel("particle squared error (normalised)")
    ax.set_title(TITLES[1].format(**artifact))
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path, stamp)


def roc_setting(number: int) -> tuple[str, dict[str, str]]:
    """The condition and the {detector: label} of Fig. ``number`` (2: the dynamics models, 3: the aggregations)."""
    return (FIG2_CONDITION, FIG2_MODELS) if number == 2 else (FIG3_CONDITION, FIG3_AGGREGATIONS)


def roc_curves(cells: list[dict], labels: dict[str, str], condition: str) -> list[dict]:
    """The ROC curve of each detector of ``labels`` {detector: label} on ``condition``, in the order of ``labels``:
    ``{"detector", "label", "auroc", "fpr", "tpr"}``; detectors without a curve there are left out."""
    chosen = {c["detector"]: c for c in cells if c["condition"] == condition and "kind" not in c
              and c.get("roc", {}).get("fpr")}
    return [{"detector": d, "label": label, "auroc": chosen[d]["auroc"], "fpr": chosen[d]["roc"]["fpr"],
             "tpr": chosen[d]["roc"]["tpr"]} for d, label in labels.items() if d in chosen]


def roc_figure(curves: list[dict], title: str, path, stamp: str | None = None) -> Path:
    """ROC curves (:func:`roc_curves`), each labelled with its AUROC."""
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    for c in curves:
        ax.plot(c["fpr"], c["tpr"], label=f"{c['label']} (AUROC {c['auroc']:.2f})")
    ax.plot([0, 1], [0, 1], color="grey", ls=":", lw=0.8)
    ax.set_xlabel("false-positive rate")
    ax.set_ylabel("true-positive rate")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    return _save(fig, path, stamp)


def _force(task: str, severity: str) -> float | None:
    found = list_scenarios(task, FIG4_SCENARIO, severity)
    return math.hypot(*found[0].parameters["force"]) if found else None


def magnitude_sweep(cells: list[dict], task: str) -> dict:
    """Fig. 4's data on ``task``: the swept magnitudes (multiples of the severe force), the force in the suite's
    units at each (``force``), the minor and severe forces, every detector's AUROC (the paper's detectors and the
    peers: PEDM's ablations and the calibrated alarms left out) and the mean return of each magnitude's episodes.

    Example:
        >>> rows = [dict(task="reacher", detector="PEDM", scenario="force", magnitude=m, auroc=a, condition="c",
        ...              **{"return": r}) for m, a, r in ((1.0, 0.6, -7.0), (0.5, 0.5, -6.0))]
        >>> sweep = magnitude_sweep(rows, "reacher")
        >>> sweep["magnitudes"], sweep["force"], sweep["minor"], sweep["auroc"]
        ([0.5, 1.0], [2.5, 5.0], 0.5, {'PEDM': [0.5, 0.6]})
    """
    sweep = sorted((c for c in cells if c["task"] == task and c.get("magnitude") is not None and "kind" not in c
                    and c["scenario"] == FIG4_SCENARIO and not c["detector"].startswith("PEDM-")),
                   key=lambda c: c["magnitude"])
    magnitudes = sorted({c["magnitude"] for c in sweep})
    auroc = {}
    for c in sweep:
        auroc.setdefault(c["detector"], {})[c["magnitude"]] = c["auroc"]
    returns = {c["magnitude"]: c["return"] for c in sweep}  # a cell's episodes are shared by its detectors
    severe = _force(task, "severe")
    return {"task": task, "magnitudes": magnitudes, "force": [m * severe for m in magnitudes],
            "minor": _force(task, "minor"), "severe": severe,
            "auroc": {d: [by.get(m) for m in magnitudes] for d, by in auroc.items()},
            "return": [returns[m] for m in magnitudes]}


def magnitude_figure(sweep: dict, path, stamp: str | None = None) -> Path:
    """Fig. 4 from :func:`magnitude_sweep`: AUROC per detector (left axis) and mean return (right axis) over the
    force, the minor (pink) and severe (brown) settings dotted as in the paper."""
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    others = iter(_SWEEP_COLOURS * 2)
    for detector, aurocs in sweep["auroc"].items():
        pedm = detector == "PEDM"
        ax.plot(sweep["force"], aurocs, marker="o", ms=3, lw=2 if pedm else 1, label=detector,
                color="black" if pedm else next(others), zorder=3 if pedm else 2)
    if sweep["minor"] is not None:
        ax.axvline(sweep["minor"], color="tab:pink", ls=":", label="minor setting")
    ax.axvline(sweep["severe"], color="brown", ls=":", label="severe setting")
    ax.set_xlabel("applied force (N)")
    ax.set_ylabel("AUROC")
    ax.set_ylim(0, 1.02)
    twin = ax.twinx()
    twin.plot(sweep["force"], sweep["return"], color="grey", ls="--", label="return")
    twin.set_ylabel("mean episode return")
    handles = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.16), fontsize=7, ncol=6)
    ax.set_title(TITLES[4].format(**sweep), fontsize=9)
    return _save(fig, path, stamp)


def all_plots(cells: list[dict], artifacts: dict[str, dict], out_dir) -> list[Path]:
    """Every figure the run supports, written to ``out_dir`` as ``figN-TASK.png`` (the paper's detectors: cells of
    the calibrated alarms left out)."""
    out_dir = Path(out_dir)
    paths = [particle_figure(a, out_dir / f"fig1-{a['task']}.png") for a in artifacts.values()]
    for task in dict.fromkeys(c["task"] for c in cells):
        own = [c for c in cells if c["task"] == task]
        for number in (2, 3):
            condition, labels = roc_setting(number)
            curves = roc_curves(own, labels, condition)
            if len(curves) > 1:
                paths.append(roc_figure(curves, TITLES[number].format(task=task, condition=condition),
                                        out_dir / f"fig{number}-{task}.png"))
        sweep = magnitude_sweep(own, task)
        if sweep["magnitudes"]:
            paths.append(magnitude_figure(sweep, out_dir / f"fig4-{task}.png"))
    return paths
