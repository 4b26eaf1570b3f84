"""PNG plots shaped like the paper's figures, drawn from a run's result cells and artifacts.

- Fig. 1: per-particle prediction error of PEDM over one perturbed episode, injection step marked.
- Fig. 2: ROC of the dynamics-model ablation (single deterministic, single probabilistic, deterministic ensemble,
  probabilistic ensemble) on the severe force scenario (the paper: HalfCheetah).
- Fig. 3: ROC per particle aggregation on the severe action-factor scenario (the paper: Reacher).
- Fig. 4: AUROC per detector and the policy's return over the force magnitude (the paper: Reacher).

Example:
    >>> import tempfile
    >>> from torchrl_ood.benchmark.plots import roc_figure
    >>> cell = {"task": "cartpole", "detector": "PEDM", "condition": "force-severe", "auroc": 0.75,
    ...         "roc": {"fpr": [0, 0.5, 1], "tpr": [0, 1, 1]}}
    >>> roc_figure([cell], {"PEDM": "prob. ensemble"}, "ROC", tempfile.mkdtemp() + "/roc.png").name
    'roc.png'
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

FIG2_MODELS = {"PEDM-1det": "single deterministic", "PEDM-1prob": "single probabilistic",
               "PEDM-ensdet": "deterministic ensemble", "PEDM": "probabilistic ensemble"}
FIG3_AGGREGATIONS = {"PEDM": "min (PEDM)", "PEDM-mean": "mean", "PEDM-median": "median", "PEDM-max": "max"}
FIG2_CONDITION, FIG3_CONDITION, FIG4_SCENARIO = "force-severe", "action_factor-severe", "force"


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def particle_figure(artifact: dict, path) -> Path:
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
    ax.set_title(f"Fig. 1 — {artifact['task']}, {artifact['condition']}: per-particle error")
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def roc_figure(cells: list[dict], labels: dict[str, str], title: str, path) -> Path:
    """ROC curves of ``cells`` (one per detector), named by ``labels`` {detector: label}."""
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    for detector, label in labels.items():
        for c in cells:
            if c["detector"] == detector and c["roc"]["fpr"]:
                ax.plot(c["roc"]["fpr"], c["roc"]["tpr"], label=f"{label} (AUROC {c['auroc']:.2f})")
    ax.plot([0, 1], [0, 1], color="grey", ls=":", lw=0.8)
    ax.set_xlabel("false-positive rate")
    ax.set_ylabel("true-positive rate")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    return _save(fig, path)


def magnitude_figure(cells: list[dict], task: str, path) -> Path:
    """Fig. 4: AUROC per detector (left axis) and mean return (right axis) over the force magnitude."""
    sweep = sorted((c for c in cells if c["task"] == task and c.get("magnitude") is not None
                    and c["scenario"] == FIG4_SCENARIO), key=lambda c: c["magnitude"])
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for detector in dict.fromkeys(c["detector"] for c in sweep if not c["detector"].startswith("PEDM-")):
        own = [c for c in sweep if c["detector"] == detector]
        ax.plot([c["magnitude"] for c in own], [c["auroc"] for c in own], marker="o", ms=3, label=detector)
    ax.axvline(1.0, color="brown", ls=":", label="severe setting")
    ax.set_xlabel("force magnitude (x severe force)")
    ax.set_ylabel("AUROC")
    ax.set_ylim(0, 1.02)
    first = [c for c in sweep if c["detector"] == sweep[0]["detector"]] if sweep else []
    twin = ax.twinx()
    twin.plot([c["magnitude"] for c in first], [c["return"] for c in first], color="grey", ls="--", label="return")
    twin.set_ylabel("mean episode return")
    handles = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="lower right", fontsize=7)
    ax.set_title(f"Fig. 4 — {task}: AUROC and return over force magnitude", fontsize=9)
    return _save(fig, path)


def all_plots(cells: list[dict], artifacts: dict[str, dict], out_dir) -> list[Path]:
    """Every figure the run supports, written to ``out_dir`` as ``figN-TASK.png`` (the paper's detectors: cells of
    the calibrated alarms left out)."""
    out_dir = Path(out_dir)
    cells = [c for c in cells if "kind" not in c]
    paths = [particle_figure(a, out_dir / f"fig1-{a['task']}.png") for a in artifacts.values()]
    for task in dict.fromkeys(c["task"] for c in cells):
        own = [c for c in cells if c["task"] == task]
        for number, condition, labels, what in ((2, FIG2_CONDITION, FIG2_MODELS, "dynamics model"),
                                                (3, FIG3_CONDITION, FIG3_AGGREGATIONS, "aggregation")):
            chosen = [c for c in own if c["condition"] == condition and c["detector"] in labels]
            if len(chosen) > 1:
                paths.append(roc_figure(chosen, labels, f"Fig. {number} — {task}, {condition}: ROC per {what}",
                                        out_dir / f"fig{number}-{task}.png"))
        if any(c.get("magnitude") is not None for c in own):
            paths.append(magnitude_figure(cells, task, out_dir / f"fig4-{task}.png"))
    return paths
