"""Thresholds calibrated on in-distribution validation scores only (paper §6.4.5).

Rules: ``"mean"`` (mean validation score), ``"max"`` (maximum), ``"k_max"`` (``k`` × maximum, the paper's 1.5),
``"quantile"`` (the ``q``-quantile: with q = 0.99 about 1 % of nominal steps are flagged).

Example:
    >>> import torch
    >>> from torchrl_ood.thresholds import compute_threshold
    >>> compute_threshold(torch.tensor([1.0, 2.0, 4.0]), "k_max", k=1.5)
    6.0
"""
from __future__ import annotations

import torch

RULES = ("mean", "max", "k_max", "quantile")


def compute_threshold(scores: torch.Tensor, rule: str = "max", k: float = 1.5, q: float = 0.99) -> float:
    """Threshold from validation ``scores`` by ``rule``; non-finite scores are refused."""
    scores = torch.as_tensor(scores, dtype=torch.float64).flatten()
    if scores.numel() == 0:
        raise ValueError("cannot calibrate a threshold on zero validation scores")
    if not torch.isfinite(scores).all():
        bad = int((~torch.isfinite(scores)).sum())
        raise ValueError(f"{bad} of {scores.numel()} validation scores are NaN/Inf: the validation data holds "
                         "non-finite values or is not in-distribution")
    if rule == "mean":
        return float(scores.mean())
    if rule == "max":
        return float(scores.max())
    if rule == "k_max":
        if k <= 0:
            raise ValueError(f"k must be > 0, got {k}")
        return float(k * scores.max())
    if rule == "quantile":
        if not 0.0 < q <= 1.0:
            raise ValueError(f"q must be in (0, 1], got {q}")
        return float(torch.quantile(scores, q))
    raise ValueError(f"unknown threshold rule {rule!r}; valid: {', '.join(RULES)}")
