"""PEDM's single-step scorers (``PEDM.step_scorer``): the batched score's arithmetic for one env step, prepared once.

An env step scores one transition per sub-env, where the cost is the number of operations, not the arithmetic
(5 members of 4 × 200 are ~0.66 M multiply-adds). The scorers here take plain tensors prepared at build time —
the first layer of all members, input z-scoring folded in, as one [in, B·H] matrix; the further layers' weights;
the log-variance bounds; the noise bank — so a step is a fixed sequence of operations, no module calls, no checks
(the caller, ``OODTransform``, checks once, or the scorer itself). Two backends compute the same thing:

- ``"numpy"`` (the default on CPU, for the sampling score with min / mean / max aggregation and the variance
  score): about 30 numpy calls (5 more per further hidden layer), each into a buffer allocated at build, on
  layers rewritten so that fewer and cheaper calls remain (:func:`_numpy_layers`: biases folded, SiLU as
  ``tanh``, the target's shift in the head, the log-variance bound in closed form, ‖r‖² inside the particle
  matmul); no host sync (CPU). It takes any float32 inputs (``checks_inputs``): a transition with NaN / inf
  scores +inf, as in ``score_step``, found by two dot products of the inputs with themselves;
- ``"torch"``: any score, any device, about 30 tensor operations, no host sync.

Why numpy on CPU, measured (tight loop of one scorer call, 1 thread, AMD EPYC 2-core machine shared at load
≈ 2.2; µs per step, single env / 8 sub-envs):

=====================================  ============  ============  ============
scorer                                 1 × 16        5 × 4 × 200   5 × 4 × 200,
                                       (K = 200)     (K = 200)     8 sub-envs
=====================================  ============  ============  ============
``"torch"`` (this module)              118–132       202–256       372–560
torch hand-fused (out= buffers, the    96–100        204–244       302–397
same rewrites; a prototype, not kept)
``"numpy"`` before these rewrites      57–60         128–142       620
``"numpy"`` (this module)              29.5          96            210
=====================================  ============  ============  ============

A torch call costs 1–3 µs before any arithmetic, a numpy call on small arrays 0.5–1 µs; ``torch.tanh`` and
``silu`` on 1000 floats cost 3–6 µs against numpy's ``tanh`` 1.1 µs (SciPy's ``expit`` 7 µs). Fusing the torch
path by hand (preallocated ``out=`` buffers) saved 20 % at most: the per-call cost remains. Both equal
:meth:`PEDM.score` to float32 rounding (the matmuls sum in another order; the rewrites round differently).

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

import math
from typing import Callable, NamedTuple

import numpy as np
import torch
from torch.nn import functional as F

from torchrl_ood.detectors.ensemble import GaussianEnsemble, gaussian_output

__all__ = ["BACKENDS", "StepTensors", "numpy_backend_error", "numpy_step_scorer", "torch_step_scorer"]

BACKENDS = ("torch", "numpy")
NUMPY_AGGREGATIONS = {"min": np.minimum, "mean": np.add, "max": np.maximum}  # their reductions aggregate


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
    if device.type != "cpu" or not (scoring == "sampling" and aggregation in NUMPY_AGGREGATIONS
                                    or scoring == "variance"):
        return ("the numpy step scorer needs a CPU PEDM with scoring='sampling' (aggregation min, mean "
                f"or max) or 'variance'; got scoring={scoring!r}, aggregation={aggregation!r} "
                f"on {device}: use backend='torch'")
    return None


def _numpy_layers(p: StepTensors, shift_mean: bool) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray | None]:
    """The ensemble's layers rewritten for :func:`numpy_step_scorer` (each rewrite exact or within rounding):

    - the first layer takes ``[s, a, 1]``: its bias is its weight's last row, one [in + 1, B·H] matrix;
    - every layer before a SiLU is halved, since silu(2y) = y + y·tanh(y) (``tanh`` is several times faster
      than the logistic function on small arrays; halving is exact in binary floating point);
    - with ``shift_mean``, the head's mean columns predict (s' − s) / σ_Δ: their bias gains μ_Δ / σ_Δ, so the
      target needs no shift;
    - the head's log-variance columns are negated, for the bound of :func:`gaussian_output` in closed form:
      exp(lo + softplus(hi − softplus(hi − raw) − lo)) = e^lo + 1 / (e^−hi + e^−raw).

    Returns the weights (the first one [in + 1, B·H], the others [B, in, out]), the biases of all but the first,
    and ``(e^−hi, e^lo, cap)`` as [3, B, 1, D] (``cap`` = 30 − lo bounds −raw, so that e^−raw cannot overflow:
    below lo − 30 the term is under e^−30 of e^lo), or ``None`` for deterministic members.
    """
    out_dim, members = p.out_dim, p.members
    with torch.no_grad():
        weights = [torch.cat([p.flat_weight, p.flat_bias[None]]) * 0.5] + [w * 0.5 for w, _ in p.rest[:-1]]
        biases = [b * 0.5 for _, b in p.rest[:-1]]
        weight, bias = p.rest[-1][0].clone(), p.rest[-1][1].clone()
        if shift_mean:
            bias[..., :out_dim] += p.delta_mean / p.delta_std
        weight[..., out_dim:], bias[..., out_dim:] = -weight[..., out_dim:], -bias[..., out_dim:]
        bounds = None if p.bounds is None else torch.stack(
            [(-p.bounds[0]).exp(), p.bounds[1].exp(), 30.0 - p.bounds[1]]).expand(3, members, 1, out_dim)
    as_array = lambda t: t.contiguous().numpy()  # noqa: E731
    return ([as_array(w) for w in [*weights, weight]], [as_array(b) for b in [*biases, bias]],
            None if bounds is None else as_array(bounds))


def numpy_step_scorer(p: StepTensors, batch: torch.Size, scoring: str, aggregation: str):
    """The ``"numpy"`` backend (see the module docstring), for a score :func:`numpy_backend_error` accepts: a
    fixed sequence of numpy calls (about 30 with one hidden layer, 5 more per further layer), each writing into a
    buffer allocated here, except the score's last two."""
    n, members, out_dim, shape = batch.numel(), p.members, p.out_dim, tuple(batch)
    width = p.flat_bias.numel() // members
    weights, biases, bounds = _numpy_layers(p, shift_mean=scoring == "sampling")
    x = np.ones((n, weights[0].shape[0]), np.float32)  # [s, a, 1]
    x_obs, x_act = x[:, :out_dim], x[:, out_dim:-1]
    first = np.empty((n, members * width), np.float32)
    hidden = [np.empty((members, n, w.shape[-1]), np.float32) for w in weights[1:]]
    tanh = [np.empty_like(h) for h in [first, *hidden[:-1]]]
    out = hidden[-1]
    mean, neg_raw = out[..., :out_dim], out[..., out_dim:]
    # [var, r·sqrt(var), r²] per member: one matmul with the bank [e², −2e, 1] / D gives all K particles' errors
    terms = np.zeros((members, n, 3 * out_dim), np.float32)
    var, scaled, squared = terms[..., :out_dim], terms[..., out_dim:2 * out_dim], terms[..., 2 * out_dim:]
    bank = np.concatenate([p.bank.numpy(), np.ones((members, out_dim, p.bank.shape[-1]), np.float32)], 1)
    bank /= np.float32(out_dim)
    errors = np.empty((members, n, bank.shape[-1]), np.float32)
    target, root = np.empty((n, out_dim), np.float32), np.empty((members, n, out_dim), np.float32)
    inv_std, first_members = (1.0 / p.delta_std).numpy(), first.reshape(n, members, width).transpose(1, 0, 2)
    reduce, layers = NUMPY_AGGREGATIONS.get(aggregation), list(zip(weights[1:], biases, hidden, tanh[1:] + [None]))
    particles = members * bank.shape[-1]

    def silu(y, t):  # of 2y (the layer is halved): y + y tanh(y)
        np.tanh(y, out=t)
        np.multiply(t, y, out=t)
        np.add(y, t, out=y)

    def step(observation, action, next_observation, state=None):
        obs, nxt = observation.numpy().reshape(n, out_dim), next_observation.numpy().reshape(n, out_dim)
        x_obs[...] = obs
        x_act[...] = action.detach().numpy().reshape(n, -1)
        if math.isfinite(np.vdot(x, x) + np.vdot(nxt, nxt)):  # NaN / inf in s, a, s' (or a huge value) fail it
            return torch.from_numpy(scores_of(obs, nxt).reshape(shape)), state
        with np.errstate(all="ignore"):  # as score_step: +inf for the transitions with NaN / inf
            scores = scores_of(obs, nxt)
        scores[~(np.isfinite(x).all(-1) & np.isfinite(nxt).all(-1))] = np.inf
        return torch.from_numpy(scores.reshape(shape)), state

    def scores_of(obs, nxt):
        silu(np.dot(x, weights[0], out=first), tanh[0])
        h = first_members
        for weight, bias, y, t in layers:
            np.add(np.matmul(h, weight, out=y), bias, out=y)
            if t is not None:
                silu(y, t)
            h = y
        if bounds is not None:
            np.minimum(neg_raw, bounds[2], out=neg_raw)
            np.add(np.exp(neg_raw, out=neg_raw), bounds[0], out=neg_raw)
            np.add(np.reciprocal(neg_raw, out=neg_raw), bounds[1], out=var)
        if scoring == "variance":  # predictive_variance
            scores = (var.mean(0) + mean.var(0)).mean(-1)
        else:  # particle_errors + aggregate of scores.py
            np.multiply(np.subtract(nxt, obs, out=target), inv_std, out=target)
            np.subtract(target, mean, out=squared)  # the residual r (squared last)
            np.multiply(squared, np.sqrt(var, out=root), out=scaled)
            np.multiply(squared, squared, out=squared)
            np.matmul(terms, bank, out=errors)
            if reduce is np.add:  # errors are >= 0 by definition (rounding aside): clip, then average
                scores = np.add.reduce(np.maximum(errors, 0.0, out=errors), axis=(0, 2)) / np.float32(particles)
            else:  # min and max commute with the clip: clip the [n] result only
                scores = reduce.reduce(errors, axis=(0, 2))
                np.maximum(scores, 0.0, out=scores)
        return scores

    step.checks_inputs = True  # see OODDetector.step_scorer: OODTransform skips its own check of the inputs
    return step
