"""Anomaly scores from an ensemble's Gaussian predictions (paper eqs. 4–6 and §6.4.1).

All functions take the ensemble's prediction for N transitions, ``mean`` and ``var`` of shape [B, N, D]
(B members, D state dimensions), and the observed ``target`` [N, D], and return one score per transition [N]
(higher = more anomalous).

The sampling score draws K particles per member, ``mean + std * eps``, and measures each particle's mean squared
error to the target. Drawing fresh normals for every transition is bound by the random number generator; with
one noise bank ``eps`` [B, K, D] shared by all transitions of a call, the per-particle error expands to

    mean_i (r_i - s_i e_ki)^2 = (|r|^2 - 2 (r*s) . e_k + (s^2) . e_k^2) / D,   r = target - mean, s = std,

one matrix product (with ``[e^2, -2 e]`` stacked once, :func:`particle_bank`) instead of a [N, B*K, D] tensor.

Example:
    >>> import torch
    >>> from torchrl_ood.scores import aggregate, particle_bank, particle_errors
    >>> mean, var, target = torch.zeros(5, 3, 4), torch.ones(5, 3, 4), torch.zeros(3, 4)
    >>> errors = particle_errors(mean, var, target, particle_bank(torch.randn(5, 200, 4)))
    >>> errors.shape, aggregate(errors, "min").shape
    (torch.Size([5, 3, 200]), torch.Size([3]))
"""
from __future__ import annotations

import math

import torch

AGGREGATIONS = ("min", "mean", "median", "max", "quantile")
SCORES = ("sampling", "pdf", "cdf", "variance")


def particle_bank(noise: torch.Tensor) -> torch.Tensor:
    """The noise bank [B, K, D] as the matmul operand of :func:`particle_errors`: ``(e^2, -2 e)`` stacked, [B, 2D, K]."""
    return torch.cat([noise.square(), -2.0 * noise], -1).transpose(1, 2).contiguous()


def particle_errors(mean: torch.Tensor, var: torch.Tensor, target: torch.Tensor, bank: torch.Tensor) -> torch.Tensor:
    """Mean squared error of every particle ``mean + sqrt(var) * e`` to ``target``: [B, N, K] (eq. 5).

    ``bank`` is :func:`particle_bank` of the noise ``e`` [B, K, D]: all K errors of a transition come out of one
    batched matmul, ``|r|^2 + [s^2, r*s] . [e^2, -2 e]``.
    """
    residual = target - mean  # [B, N, D] (target broadcast over the members)
    sq_norm = residual.square().sum(-1, keepdim=True)  # [B, N, 1]
    errors = torch.baddbmm(sq_norm, torch.cat([var, residual * var.sqrt()], -1), bank)
    # Rounding can push a tiny true error below zero when |r|^2 dominates; errors are non-negative by definition.
    return errors.div_(target.shape[-1]).clamp_min_(0.0)


def aggregate(errors: torch.Tensor, how: str = "min", q: float = 0.5) -> torch.Tensor:
    """Aggregate per-particle errors [B, N, K] (members, transitions, particles) to one score each [N] (eq. 6)."""
    if how == "min":
        return errors.amin(dim=(0, 2))
    if how == "mean":
        return errors.mean(dim=(0, 2))
    if how == "max":
        return errors.amax(dim=(0, 2))
    flat = errors.transpose(0, 1).reshape(errors.shape[1], -1)
    if how == "median":
        return flat.median(-1).values
    if how == "quantile":
        return torch.quantile(flat, q, dim=-1)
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
