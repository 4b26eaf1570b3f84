"""PEDM's single-step scorers (``PEDM.step_scorer``): the batched score's arithmetic for one env step, prepared once.

An env step scores one transition per sub-env, where the cost is the number of operations, not the arithmetic
(5 members of 4 × 200 are ~0.66 M multiply-adds). The scorers here take plain tensors prepared at build time —
the first layer of all members, input z-scoring folded in, as one [in, B·H] matrix; the further layers' weights;
the log-variance bounds; the noise bank — so a step is a fixed sequence of operations, no module calls, no checks
(the caller, ``OODTransform``, checks once, or the scorer itself). Two backends compute the same thing:

- ``"numpy"`` (the default on CPU, for the sampling score with min / mean / max aggregation and the variance
  score): one call of the compiled :func:`~torchrl_ood.detectors.step_kernels.pedm_step` (numba) per step on
  numpy views of the inputs — the float32 forward (BLAS products, a vectorised float32 SiLU), the target's shift
  folded into the head, the log-variance bound in closed form, the particle errors as one product with the bank
  per member, then the aggregation; no host sync (CPU). It takes any float32 inputs (``checks_inputs``): a
  transition with NaN / inf in s, a or s' scores +inf, as in ``score_step``, and a NaN prediction stays NaN for
  the caller to flag;
- ``"torch"``: any score, any device, about 30 tensor operations, no host sync.

Why compiled on CPU, measured (one scorer call in a tight loop, thread CPU time, median of 7 blocks, 1 thread, the
candidates interleaved in one process on an AMD EPYC 2-core machine shared with two trainings, load 2.4–2.5; µs
per step, K = 200):

===========================================  ==========  ===========  ============  ==============
scorer                                       1 × 16      1 × 16,      5 × 4 × 200   5 × 4 × 200,
                                                         8 sub-envs                 8 sub-envs
===========================================  ==========  ===========  ============  ==============
``"torch"`` (this module)                    120         165          285           473
numpy, hand-fused (~30 calls, main 0914a1d)  53          82           122           231
compiled (``"numpy"``, this module)          20          55           94            256
===========================================  ==========  ===========  ============  ==============

``torch.compile`` of the ``"torch"`` scorer, in the same session (load 2.8): 65 µs at 1 × 16 (36 s to compile),
259 µs at 5 × 4 × 200; it needs a C++ compiler at run time. Both backends equal :meth:`PEDM.score` to float32
rounding (the products sum in another order).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood import PEDM
    >>> s, a = torch.randn(2, 30, 3), torch.randn(2, 30, 1)
    >>> td = TensorDict({"observation": s, "action": a, "next": {"observation": s + a}}, [2, 30])
    >>> pedm = PEDM.fit(td, hidden=(8,), max_epochs=1, progress=False)
    >>> step = pedm.step_scorer(torch.Size([]), backend="numpy")
    >>> score, _ = step(s[0, 0], a[0, 0], s[0, 0] + a[0, 0], None)
    >>> torch.allclose(score, pedm.score(td[0, :1])[0], rtol=1e-5, atol=1e-5)  # SCORE_TOLERANCE
    True
"""
from __future__ import annotations

import importlib
from types import ModuleType
from typing import Callable, NamedTuple

import numpy as np
import torch
from torch.nn import functional as F

from torchrl_ood.detectors.ensemble import GaussianEnsemble, gaussian_output

__all__ = ["BACKENDS", "StepTensors", "numpy_backend_error", "numpy_step_scorer", "step_kernels", "torch_step_scorer"]

BACKENDS = ("torch", "numpy")
_AGGREGATIONS = ("min", "mean", "max")  # the sampling score's aggregations of the numpy backend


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


def numpy_backend_error(scoring: str, aggregation: str, device: torch.device) -> str | None:
    """Why the ``"numpy"`` backend cannot compute this score (``None`` when it can: CPU, sampling with min / mean /
    max aggregation, or variance)."""
    if device.type != "cpu" or not (scoring == "sampling" and aggregation in _AGGREGATIONS
                                    or scoring == "variance"):
        return ("the numpy step scorer needs a CPU PEDM with scoring='sampling' (aggregation min, mean "
                f"or max) or 'variance'; got scoring={scoring!r}, aggregation={aggregation!r} "
                f"on {device}: use backend='torch'")
    return None


def step_kernels() -> ModuleType:
    """:mod:`torchrl_ood.detectors.step_kernels`, imported when the first CPU scorer is built: it imports numba
    (half a second), which ``import torchrl_ood`` and its detectors' modules do not."""
    return importlib.import_module("torchrl_ood.detectors.step_kernels")


def numpy_step_scorer(p: StepTensors, batch: torch.Size, scoring: str, aggregation: str):
    """The ``"numpy"`` backend (see the module docstring), for a score :func:`numpy_backend_error` accepts: one
    call of the compiled :func:`~torchrl_ood.detectors.step_kernels.pedm_step` per step, on arrays prepared
    here."""
    kernels = step_kernels()
    n, members, out_dim, shape = batch.numel(), p.members, p.out_dim, tuple(batch)
    width = p.flat_bias.numel() // members
    first = (p.flat_weight.reshape(-1, members, width).transpose(0, 1), p.flat_bias.reshape(members, 1, width))
    layers = kernels.ensemble_arrays([first, *p.rest], n, np.float32)
    if scoring == "sampling":  # the head's mean predicts (s' - s) / sd_delta: the target needs no shift
        layers[4][:, :out_dim] += (p.delta_mean / p.delta_std).numpy()
    x = np.zeros((n, layers[0].shape[0]), np.float32)
    x[:, -1] = 1.0
    how = 3 if scoring == "variance" else _AGGREGATIONS.index(aggregation)
    arrays = (x, *layers, kernels.variance_terms(p.bounds, members, out_dim), (1.0 / p.delta_std).numpy(),
              p.bank.contiguous().numpy(), np.empty((n, 2 * out_dim), np.float32), np.empty(n, np.float32),
              np.empty((n, p.bank.shape[-1]), np.float32), np.empty((n, out_dim), np.float32),
              np.empty(n, np.bool_), how)
    kernel = kernels.pedm_step

    def step(observation, action, next_observation, state=None):
        score = np.empty(n, np.float32)
        kernel(observation.numpy().reshape(n, -1), action.detach().numpy().reshape(n, -1),
               next_observation.numpy().reshape(n, -1), arrays, score)
        return torch.from_numpy(score.reshape(shape)), state

    step.checks_inputs = True  # see OODDetector.step_scorer: OODTransform skips its own check of the inputs
    return step
