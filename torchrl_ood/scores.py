"""Anomaly scores from an ensemble's Gaussian predictions (paper eqs. 4–6 and §6.4.1).

All functions take the ensemble's prediction for N transitions, ``mean`` and ``var`` of shape [B, N, D]
(B members, D state dimensions), and the observed ``target`` [N, D], and return one score per transition [N]
(higher = more anomalous).

The sampling score draws K particles per member, ``mean + std * eps``, and measures each particle's mean squared
error to the target. Drawing fresh normals for every transition is bound by the random number generator; with
one noise bank ``eps`` [B, K, D] shared by all transitions of a call, the per-particle error expands to

    mean_i (r_i - s_i e_ki)^2 = (|r|^2 - 2 (r*s) . e_k + (s^2) . e_k^2) / D,   r = target - mean, s = std,

two matrix products instead of a [N, B*K, D] tensor.

Example:
    >>> import torch
    >>> from torchrl_ood.scores import particle_errors, aggregate
    >>> mean, var, target = torch.zeros(5, 3, 4), torch.ones(5, 3, 4), torch.zeros(3, 4)
    >>> errors = particle_errors(mean, var, target, torch.randn(5, 200, 4))
    >>> errors.shape, aggregate(errors, "min").shape
    (torch.Size([3, 1000]), torch.Size([3]))
"""
from __future__ import annotations

import math

import torch

AGGREGATIONS = ("min", "mean", "median", "max", "quantile")
SCORES = ("sampling", "pdf", "cdf", "variance")


def particle_errors(mean: torch.Tensor, var: torch.Tensor, target: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """Mean squared error of every particle ``mean + sqrt(var) * noise`` to ``target``: [N, B*K] (eq. 5)."""
    residual = target.unsqueeze(0) - mean  # [B, N, D]
    std = var.sqrt()
    dim = target.shape[-1]
    sq_norm = residual.square().sum(-1, keepdim=True)  # [B, N, 1]
    cross = torch.bmm(residual * std, noise.transpose(1, 2))  # [B, N, K]
    spread = torch.bmm(var, noise.square().transpose(1, 2))  # [B, N, K]
    # Rounding can push a tiny true error below zero when |r|^2 dominates; errors are non-negative by definition.
    errors = ((sq_norm - 2.0 * cross + spread) / dim).clamp_min_(0.0)
    return errors.permute(1, 0, 2).reshape(target.shape[0], -1)


def aggregate(errors: torch.Tensor, how: str = "min", q: float = 0.5) -> torch.Tensor:
    """Aggregate per-particle errors [N, P] to one score per transition [N] (eq. 6)."""
    if how == "min":
        return errors.amin(-1)
    if how == "mean":
        return errors.mean(-1)
    if how == "median":
        return errors.median(-1).values
    if how == "max":
        return errors.amax(-1)
    if how == "quantile":
        return torch.quantile(errors, q, dim=-1)
    raise ValueError(f"unknown aggregation {how!r}; valid: {', '.join(AGGREGATIONS)}")


def mixture_nll(mean: torch.Tensor, var: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of ``target`` under the equal-weight mixture of the members' Gaussians: [N]."""
    log_prob = -0.5 * (((target.unsqueeze(0) - mean).square() / var) + var.log() + math.log(2 * math.pi)).sum(-1)
    return -(torch.logsumexp(log_prob, dim=0) - math.log(mean.shape[0]))


def pvalue_score(mean: torch.Tensor, var: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Hypothesis-test score: mean over members and dims of ``-log p``, p the two-sided Gaussian tail probability.

    ``log p`` is computed with ``special.log_ndtr`` so that far-out targets keep a finite, growing score.
    """
    z = (target.unsqueeze(0) - mean).abs() / var.sqrt()
    log_p = math.log(2.0) + torch.special.log_ndtr(-z)
    return -log_p.mean(dim=(0, 2))


def predictive_variance(mean: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """Variance of the particle cloud, averaged over dims (law of total variance, no sampling): [N]."""
    return (var.mean(0) + mean.var(0, unbiased=False)).mean(-1)
