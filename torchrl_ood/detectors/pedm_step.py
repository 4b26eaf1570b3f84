"""PEDM's single-step scorers (``PEDM.step_scorer``): the batched score's arithmetic for one env step, prepared once.

An env step scores one transition per sub-env, where the cost is the number of operations, not the arithmetic
(5 members of 4 × 200 are ~0.66 M multiply-adds). The scorers here take plain tensors prepared at build time —
the first layer of all members, input z-scoring folded in, as one [in, B·H] matrix; the further layers' weights;
the log-variance bounds; the noise bank — so a step is ``cat``, one matrix-vector product, one batched matmul per
further layer, the log-variance bounds, the standardised target and the score: no module calls, no checks (the
caller, ``OODTransform``, checks once). Two backends compute the same thing:

- ``"torch"`` (default): about 30 tensor operations, any scoring, any device;
- ``"numpy"`` (optional, CPU, sampling score with min / mean / max aggregation or the variance score): the same
  arithmetic in numpy, whose per-operation cost on small arrays is a fraction of torch's.

Both equal :meth:`PEDM.score` to float32 rounding (the matmuls sum in another order).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood import PEDM
    >>> s, a = torch.randn(2, 30, 3), torch.randn(2, 30, 1)
    >>> td = TensorDict({"observation": s, "action": a, "next": {"observation": s + a}}, [2, 30])
    >>> pedm = PEDM.fit(td, hidden=(8,), max_epochs=1, progress=False)
    >>> step = pedm.step_scorer(torch.Size([]), backend="numpy")
    >>> score, _ = step(s[0, 0], a[0, 0], s[0, 0] + a[0, 0], None)
    >>> torch.allclose(score, pedm.score(td[0, :1])[0], rtol=1e-5)
    True
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np
import torch
from torch.nn import functional as F

from torchrl_ood.detectors.ensemble import GaussianEnsemble, gaussian_output

__all__ = ["BACKENDS", "StepTensors", "check_numpy_backend", "numpy_step_scorer", "torch_step_scorer"]

BACKENDS = ("torch", "numpy")
NUMPY_AGGREGATIONS = {"min": np.min, "mean": np.mean, "max": np.max}


class StepTensors(NamedTuple):
    """What a step scorer computes with, prepared once per scorer by :meth:`StepTensors.of`.

    Example:
        >>> import torch
        >>> from torchrl_ood.detectors.ensemble import GaussianEnsemble
        >>> net = GaussianEnsemble(in_dim=4, out_dim=3, hidden=(8,), members=2)
        >>> first = (net.hidden[0].weight, net.hidden[0].bias)
        >>> t = StepTensors.of(net, first, torch.zeros(2, 6, 5), torch.zeros(3), torch.ones(3), probabilistic=True)
        >>> t.flat_weight.shape, t.members, t.out_dim
        (torch.Size([4, 16]), 2, 3)
    """

    flat_weight: torch.Tensor  # [in, B*H]: every member's first layer, input normalisation folded in
    flat_bias: torch.Tensor  # [B*H]
    rest: list[tuple[torch.Tensor, torch.Tensor]]  # (weight [B, in, out], bias [B, 1, out]) of the further layers
    bounds: tuple[torch.Tensor, torch.Tensor] | None  # (max_logvar, min_logvar); None for deterministic members
    delta_mean: torch.Tensor
    delta_std: torch.Tensor
    bank: torch.Tensor  # the sampling score's noise bank [B, 2D, K]

    @classmethod
    def of(cls, net: GaussianEnsemble, first_layer: tuple[torch.Tensor, torch.Tensor], bank: torch.Tensor,
           delta_mean: torch.Tensor, delta_std: torch.Tensor, probabilistic: bool) -> StepTensors:
        """From the ensemble, its first layer with the input z-scoring folded in (weight [B, in, H], bias
        [B, 1, H]), the noise bank and the state change's standardisation (``PEDM.inference_tensors`` gives the
        first two)."""
        weight, bias = first_layer
        with torch.no_grad():
            members, width = weight.shape[0], weight.shape[-1]
            return cls(weight.permute(1, 0, 2).reshape(weight.shape[1], members * width),
                       bias.reshape(members * width),
                       [(layer.weight.detach(), layer.bias.detach()) for layer in net.layers[1:]],
                       (net.max_logvar.detach(), net.min_logvar.detach()) if probabilistic else None,
                       delta_mean.clone(), delta_std.clone(), bank)

    @property
    def members(self) -> int:
        return self.rest[-1][0].shape[0]

    @property
    def out_dim(self) -> int:
        return self.delta_mean.numel()


def torch_step_scorer(p: StepTensors, score: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
                      batch: torch.Size):
    """The ``"torch"`` backend (see the module docstring); ``score(mean, var, target) -> [N]`` is the detector's."""
    n, members, out_dim = batch.numel(), p.members, p.out_dim
    width = p.flat_bias.numel() // members
    if not batch:  # a single env: s, a, s' are vectors
        weight_t = p.flat_weight.t().contiguous()

        def first_layer(x):
            return torch.addmv(p.flat_bias, weight_t, x).view(members, 1, width)
    else:
        def first_layer(x):
            return torch.addmm(p.flat_bias, x.reshape(n, -1), p.flat_weight).view(n, members, width).transpose(0, 1)

    rest, bounds, delta_mean, delta_std = p.rest, p.bounds, p.delta_mean, p.delta_std

    def step(observation, action, next_observation, state=None):
        hidden = F.silu(first_layer(torch.cat([observation, action], -1)), inplace=True)
        mean, logvar = gaussian_output(hidden, rest, bounds, out_dim, inplace=True)
        target = (next_observation - observation).sub_(delta_mean).div_(delta_std).reshape(n, out_dim)
        return score(mean, logvar.exp(), target).reshape(batch), state

    return step


def check_numpy_backend(scoring: str, aggregation: str, device: torch.device) -> None:
    """``ValueError`` unless the ``"numpy"`` backend computes this score: CPU, sampling (min / mean / max) or
    variance."""
    if device.type != "cpu" or not (scoring == "sampling" and aggregation in NUMPY_AGGREGATIONS
                                    or scoring == "variance"):
        raise ValueError("the numpy step scorer needs a CPU PEDM with scoring='sampling' (aggregation min, mean "
                         f"or max) or 'variance'; got scoring={scoring!r}, aggregation={aggregation!r} "
                         f"on {device}: use backend='torch'")


def numpy_step_scorer(p: StepTensors, batch: torch.Size, scoring: str, aggregation: str):
    """The ``"numpy"`` backend (see the module docstring), for a score :func:`check_numpy_backend` accepts."""
    sampling = scoring == "sampling"
    n, members, out_dim = batch.numel(), p.members, p.out_dim
    width = p.flat_bias.numel() // members
    flat_weight_t, flat_weight, flat_bias = p.flat_weight.t().contiguous().numpy(), p.flat_weight.numpy(), p.flat_bias.numpy()
    rest = [(w.numpy(), b.numpy()) for w, b in p.rest]
    bounds = None if p.bounds is None else tuple(b.numpy() for b in p.bounds)
    delta_mean, delta_std, bank = p.delta_mean.numpy(), p.delta_std.numpy(), p.bank.numpy()
    reduce, shape = NUMPY_AGGREGATIONS.get(aggregation), tuple(batch)
    from scipy.special import expit  # SciPy loads with the numpy backend only, once per scorer: import cost, issue 18

    def forward(observation, action):
        """Members' (mean, var) [B, n, D] (the same layers as ``gaussian_output``)."""
        if not batch:
            hidden = (flat_weight_t @ np.concatenate([observation, action]) + flat_bias).reshape(members, 1, width)
        else:
            x = np.concatenate([observation, action], -1).reshape(n, -1)
            hidden = (x @ flat_weight + flat_bias).reshape(n, members, width).transpose(1, 0, 2)
        hidden *= expit(hidden)
        for weight, bias in rest[:-1]:
            hidden = np.matmul(hidden, weight)
            hidden += bias
            hidden *= expit(hidden)
        out = np.matmul(hidden, rest[-1][0])
        out += rest[-1][1]
        if bounds is None:
            return out, np.zeros_like(out)
        max_logvar, min_logvar = bounds
        logvar = max_logvar - np.logaddexp(0.0, max_logvar - out[..., out_dim:])
        return out[..., :out_dim], np.exp(min_logvar + np.logaddexp(0.0, logvar - min_logvar))

    def step(observation, action, next_observation, state=None):
        obs, mean_var = observation.numpy(), forward(observation.numpy(), action.numpy())
        mean, var = mean_var
        if sampling:  # particle_errors + aggregate of scores.py
            residual = ((next_observation.numpy() - obs - delta_mean) / delta_std).reshape(n, out_dim) - mean
            errors = np.matmul(np.concatenate([var, residual * np.sqrt(var)], -1), bank)
            errors += np.square(residual).sum(-1, keepdims=True)
            errors /= out_dim
            scores = reduce(np.maximum(errors, 0.0, out=errors), axis=(0, 2))
        else:  # predictive_variance
            scores = (var.mean(0) + mean.var(0)).mean(-1)
        return torch.from_numpy(np.asarray(scores, dtype=np.float32).reshape(shape)), state

    return step
