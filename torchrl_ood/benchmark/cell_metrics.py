"""Metrics of one result cell (task, scenario cell, detector) from per-episode scores, labels and returns.

Threshold-free metrics pool all transitions (AUROC, AP, FPR at 95 % TPR, a ROC curve for the plots); alarm
metrics are computed at every threshold rule calibrated on the nominal validation episodes (``mean``, ``max``,
``k_max`` = k × max): F1, flag rate after onset, share of episodes detected, median delay, false alarms per
episode before onset. Returns are compared with the nominal test episodes' mean return.

Example:
    >>> import torch
    >>> scores = [torch.tensor([0.1, 0.2, 0.9, 0.8]), torch.tensor([0.2, 0.7, 0.9, 0.1])]
    >>> labels = [torch.tensor([0, 0, 1, 1]), torch.tensor([0, 1, 1, 1])]
    >>> m = perturbed_cell_metrics(scores, labels, [10.0, 8.0], {"max": 0.5}, nominal_return=10.0)
    >>> m["auroc"], m["alarms"]["max"]["median_delay"], m["return_change"]
    (0.8333333333333334, 0.0, -0.1)
"""
from __future__ import annotations

import math

import numpy as np
import torch
from sklearn.metrics import roc_curve

from torchrl_ood import metrics

ROC_POINTS = 200


def roc_points(scores: torch.Tensor, labels: torch.Tensor, points: int = ROC_POINTS) -> dict:
    """A ROC curve thinned to at most ``points`` points (both ends kept); empty lists with a single class."""
    y = labels.flatten().bool().numpy()
    if y.all() or not y.any():
        return {"fpr": [], "tpr": []}
    s = torch.nan_to_num(scores.flatten().double(), posinf=float(scores[torch.isfinite(scores)].max()) + 1.0)
    fpr, tpr, _ = roc_curve(y, s.numpy())
    keep = np.unique(np.linspace(0, len(fpr) - 1, min(points, len(fpr))).round().astype(int))
    return {"fpr": fpr[keep].round(5).tolist(), "tpr": tpr[keep].round(5).tolist()}


def _alarms(scores: list, onsets: list, threshold: float, labels: torch.Tensor) -> dict:
    flags = [s > threshold for s in scores]
    stats = metrics.episode_alarm_stats(flags, onsets)
    before = [int(f[: len(f) if o is None else o].sum()) for f, o in zip(flags, onsets)]
    stats["false_alarms_per_episode"] = float(np.mean(before))
    stats["f1"] = metrics.f1(torch.cat(flags), labels)
    return stats


def _onset(label: torch.Tensor) -> int | None:
    hit = label.flatten().bool().nonzero()
    return int(hit[0]) if hit.numel() else None


def perturbed_cell_metrics(scores: list, labels: list, returns: list, thresholds: dict,
                           nominal_return: float) -> dict:
    """Metrics of a perturbed cell: per-episode ``scores`` / ``labels`` [T_i], episode ``returns``,
    ``thresholds`` {rule: value} and the nominal test episodes' mean return."""
    pooled_s = torch.cat([s.flatten() for s in scores])
    pooled_y = torch.cat([y.flatten() for y in labels]).bool()
    onsets = [_onset(y) for y in labels]
    mean_return = float(np.mean(returns))
    change = (mean_return - nominal_return) / abs(nominal_return) if nominal_return else math.nan
    return {
        "auroc": metrics.auroc(pooled_s, pooled_y),
        "ap": metrics.average_precision(pooled_s, pooled_y),
        "fpr95": metrics.fpr_at_tpr(pooled_s, pooled_y),
        "alarms": {rule: _alarms(scores, onsets, t, pooled_y) for rule, t in thresholds.items()},
        "return": mean_return,
        "return_change": change,
        "episodes": len(scores),
        "transitions": int(pooled_s.numel()),
        "ood_share": float(pooled_y.float().mean()),
        "roc": roc_points(pooled_s, pooled_y),
    }


def nominal_cell_metrics(scores: list, returns: list, thresholds: dict) -> dict:
    """False alarms on fully nominal test episodes at each threshold rule, and their mean return.

    Example:
        >>> m = nominal_cell_metrics([torch.tensor([0.1, 0.6, 0.7])], [5.0], {"max": 0.5})
        >>> m["alarms"]["max"]
        {'false_alarms_per_episode': 2.0, 'false_alarm_episodes': 1.0, 'flag_rate': 0.6666666666666666}
    """
    alarms = {}
    for rule, t in thresholds.items():
        flags = [s > t for s in scores]
        alarms[rule] = {
            "false_alarms_per_episode": float(np.mean([int(f.sum()) for f in flags])),
            "false_alarm_episodes": float(np.mean([bool(f.any()) for f in flags])),
            "flag_rate": float(torch.cat(flags).double().mean()),
        }
    return {"alarms": alarms, "return": float(np.mean(returns)), "episodes": len(scores),
            "transitions": int(sum(s.numel() for s in scores))}
