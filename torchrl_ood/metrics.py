"""Detection metrics over labelled episodes (paper §6 and the benchmark issue).

Threshold-free metrics pool the transitions of all episodes (as the paper does): AUROC, average precision, FPR
at 95 % TPR. Alarm metrics use the calibrated flags per episode: flag rate before and after onset, F1, detection
delay (steps from onset to the first flag at or after it) and the share of perturbed episodes detected.

Example:
    >>> import torch
    >>> from torchrl_ood.metrics import auroc, detection_delay
    >>> auroc(torch.tensor([0.1, 0.2, 0.8, 0.9]), torch.tensor([0, 0, 1, 1]))
    1.0
    >>> detection_delay(torch.tensor([0, 0, 1, 1, 1]), onset=1)
    1
"""
from __future__ import annotations

import math

import torch


def _sklearn():
    """``sklearn.metrics``, imported on first use: scikit-learn (with SciPy and pandas) costs about a second, and
    ``import torchrl_ood`` must not pay it (issue 18)."""
    import sklearn.metrics  # scikit-learn on first use (see above)

    return sklearn.metrics


def _np(x):
    return torch.as_tensor(x).detach().flatten().double().cpu().numpy()


def _finite_scores(scores):
    """sklearn refuses inf: map +inf (the safe score of a non-finite input) above every finite score."""
    s = _np(scores)
    finite = s[~(s == math.inf)]
    top = finite.max() + 1.0 if finite.size else 1.0
    s[s == math.inf] = top
    return s


def auroc(scores, labels) -> float:
    """Area under the ROC curve (NaN when only one class is present)."""
    y = _np(labels).astype(bool)
    if y.all() or not y.any():
        return float("nan")
    return float(_sklearn().roc_auc_score(y, _finite_scores(scores)))


def average_precision(scores, labels) -> float:
    y = _np(labels).astype(bool)
    if not y.any():
        return float("nan")
    return float(_sklearn().average_precision_score(y, _finite_scores(scores)))


def fpr_at_tpr(scores, labels, tpr: float = 0.95) -> float:
    """False-positive rate at the first threshold reaching ``tpr`` true-positive rate."""
    y = _np(labels).astype(bool)
    if y.all() or not y.any():
        return float("nan")
    fpr, tprs, _ = _sklearn().roc_curve(y, _finite_scores(scores))
    return float(fpr[(tprs >= tpr).argmax()])


def f1(flags, labels) -> float:
    return float(_sklearn().f1_score(_np(labels).astype(bool), _np(flags).astype(bool), zero_division=0.0))


def detection_delay(flags, onset: int) -> int | None:
    """Steps from ``onset`` to the first flag at or after it; None if never flagged after onset."""
    after = torch.as_tensor(flags).flatten()[onset:].bool()
    hits = after.nonzero()
    return int(hits[0]) if hits.numel() else None


def episode_alarm_stats(flags: list, onsets: list) -> dict:
    """Flag rates before / after onset, false alarms, and delays over episodes.

    ``flags`` is a list of per-episode bool tensors [T_i]; ``onsets`` the index of each episode's first OOD
    transition (``None`` or ``>= T_i`` for a nominal episode).
    """
    before, after, delays, false_alarm_eps, n_pert = [], [], [], 0, 0
    for f, onset in zip(flags, onsets):
        f = torch.as_tensor(f).flatten().bool()
        onset = len(f) if onset is None else min(int(onset), len(f))
        before.append(f[:onset])
        after.append(f[onset:])
        false_alarm_eps += bool(f[:onset].any())
        if onset < len(f):
            n_pert += 1
            delays.append(detection_delay(f, onset))
    pre, post = torch.cat(before), torch.cat(after)
    detected = [d for d in delays if d is not None]
    return {
        "flag_rate_before": float(pre.float().mean()) if pre.numel() else float("nan"),
        "flag_rate_after": float(post.float().mean()) if post.numel() else float("nan"),
        "false_alarm_episodes": false_alarm_eps / max(len(flags), 1),
        "detected_share": len(detected) / n_pert if n_pert else float("nan"),
        "median_delay": float(torch.tensor(detected, dtype=torch.float).quantile(0.5)) if detected else float("nan"),
    }


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a share ``k / n``.

    Example:
        >>> [round(x, 3) for x in wilson(0, 20)]
        [0.0, 0.161]
    """
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    centre, half = (p + z * z / (2 * n)), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (max(0.0, (centre - half) / (1 + z * z / n)), min(1.0, (centre + half) / (1 + z * z / n)))


def clopper_pearson(k: int, n: int, alpha: float = 0.05) -> tuple[float, float]:
    """The exact (Clopper-Pearson) ``1 - alpha`` interval of a share ``k / n``.

    Example:
        >>> [round(x, 4) for x in clopper_pearson(1, 40)]
        [0.0006, 0.1316]
    """
    from scipy.stats import beta  # SciPy on first use, as scikit-learn in _sklearn (import time)

    if n == 0:
        return (math.nan, math.nan)
    low = float(beta.ppf(alpha / 2, k, n - k + 1)) if k > 0 else 0.0
    high = float(beta.ppf(1 - alpha / 2, k + 1, n - k)) if k < n else 1.0
    return (low, high)
