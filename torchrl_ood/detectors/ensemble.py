"""A bootstrapped ensemble of Gaussian MLPs whose weights are held batched as [B, in, out].

All members run in one ``baddbmm`` per layer: no Python loop over members. Each member outputs a mean and a
log-variance per output dimension; the log-variance is soft-bounded between learnable per-member limits
(two softplus steps), trained with a small penalty that keeps the bounds tight.

Example:
    >>> import torch
    >>> from torchrl_ood.detectors.ensemble import GaussianEnsemble
    >>> net = GaussianEnsemble(in_dim=4, out_dim=3, hidden=(32, 32), members=5)
    >>> mean, logvar = net(torch.randn(5, 10, 4))
    >>> mean.shape, logvar.shape
    (torch.Size([5, 10, 3]), torch.Size([5, 10, 3]))
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn
from torch.nn import functional as F


def gaussian_output(x: torch.Tensor, params: Sequence[tuple[torch.Tensor, torch.Tensor]],
                    bounds: tuple[torch.Tensor, torch.Tensor] | None, out_dim: int, inplace: bool = False
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean, log-variance) [B, N, out_dim] of ``x`` [B, N, in] through the layers ``params`` = [(weight, bias)].

    SiLU between layers; the last layer's output is the mean and a raw log-variance soft-bounded between
    ``bounds`` = (max_logvar, min_logvar); ``bounds=None`` is a point prediction (log-variance ``-inf``). Plain
    tensors, no module calls: this also runs once per env step (``PEDM.step_scorer``).
    """
    for weight, bias in params[:-1]:
        x = F.silu(torch.baddbmm(bias, x, weight), inplace=inplace)
    out = torch.baddbmm(params[-1][1], x, params[-1][0])
    if bounds is None:  # a point prediction: zero variance, so every particle is the mean
        return out, torch.full_like(out, -math.inf)
    max_logvar, min_logvar = bounds
    raw_logvar = out[..., out_dim:]
    logvar = max_logvar - F.softplus(max_logvar - raw_logvar)
    return out[..., :out_dim], min_logvar + F.softplus(logvar - min_logvar)


class EnsembleLinear(nn.Module):
    """``B`` independent linear layers applied to inputs [B, N, in] in one batched matmul.

    Example:
        >>> import torch
        >>> from torchrl_ood.detectors.ensemble import EnsembleLinear
        >>> EnsembleLinear(members=5, in_dim=4, out_dim=8)(torch.randn(5, 10, 4)).shape
        torch.Size([5, 10, 8])
    """

    def __init__(self, members: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(members, 1, out_dim))
        # Truncated normal with std 1 / (2 sqrt(in)), the PETS initialisation.
        std = 1.0 / (2.0 * math.sqrt(in_dim))
        nn.init.trunc_normal_(self.weight, std=std, a=-2 * std, b=2 * std)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class GaussianEnsemble(nn.Module):
    """``members`` Gaussian MLPs (SiLU) mapping [B, N, in_dim] to (mean, log-variance) [B, N, out_dim] each.

    With ``probabilistic=False`` the members are deterministic (the ablation of the paper's Fig. 2): training
    reduces to mean squared error and the log-variance is ``-inf`` (zero variance, a point prediction).

    Example:
        >>> import torch
        >>> from torchrl_ood.detectors.ensemble import GaussianEnsemble
        >>> net = GaussianEnsemble(in_dim=4, out_dim=3, hidden=(32,), members=5)
        >>> loss = net.loss(torch.randn(5, 16, 4), torch.randn(5, 16, 3), weight_decay=[1e-4, 1e-4])
        >>> loss.backward(); net.head.weight.grad.shape
        torch.Size([5, 32, 6])
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: Sequence[int] = (200, 200, 200, 200), members: int = 5,
                 probabilistic: bool = True):
        super().__init__()
        self.members, self.out_dim, self.probabilistic = members, out_dim, probabilistic
        widths = [in_dim, *hidden]
        self.hidden = nn.ModuleList(EnsembleLinear(members, a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.head = EnsembleLinear(members, widths[-1], 2 * out_dim if probabilistic else out_dim)
        self.max_logvar = nn.Parameter(torch.full((members, 1, out_dim), 0.5))
        self.min_logvar = nn.Parameter(torch.full((members, 1, out_dim), -10.0))

    @property
    def layers(self) -> list[EnsembleLinear]:
        return [*self.hidden, self.head]

    def forward(self, x: torch.Tensor, first_layer: tuple[torch.Tensor, torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log-variance) of x [B, N, in_dim] (an expanded view is fine); ``first_layer`` = (weight,
        bias) replaces the first layer's tensors (PEDM folds its input normalisation into them)."""
        params = [(layer.weight, layer.bias) for layer in self.layers]
        if first_layer is not None:
            params[0] = first_layer
        bounds = (self.max_logvar, self.min_logvar) if self.probabilistic else None
        # activations in place when no gradient is needed
        return gaussian_output(x, params, bounds, self.out_dim, inplace=not torch.is_grad_enabled())

    def loss(self, x: torch.Tensor, target: torch.Tensor, weight_decay: Sequence[float]) -> torch.Tensor:
        """Gaussian NLL (eq. 2) summed over members + log-variance bound penalty + per-layer L2."""
        mean, logvar = self(x)
        if self.probabilistic:
            nll = ((mean - target).square() * torch.exp(-logvar) + logvar).mean(dim=(1, 2)).sum()
            nll = nll + 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())
        else:
            nll = (mean - target).square().mean(dim=(1, 2)).sum()
        l2 = sum(wd * layer.weight.square().sum() / 2 for wd, layer in zip(weight_decay, self.layers))
        return nll + l2
