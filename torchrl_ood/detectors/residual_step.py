"""The ResidualDetector's single-step scorer in numpy (``ResidualDetector.step_scorer(batch, backend="numpy")``).

One env step scores one transition per sub-env. The arithmetic is the batched score's (:mod:`.residual`): the
ensemble's forward pass in float64 at (s, a) and (s, 0), the model-whitened residual, its empirical whitening, the
projections, one EWMA update and the statistics in Gumbel units. In torch each of those ~60 small operations costs
a few microseconds of dispatch; here every fitted tensor is converted once, when the scorer is built (the
triangular solve becomes a product with the precomputed inverse of L), and a step is a fixed sequence of numpy
operations on arrays of a few dozen numbers, with no host sync but the final conversion of the score.

Equal to :meth:`ResidualDetector.score` within ``SCORE_TOLERANCE`` (the float64 part rounds in another order;
the EWMA state and the statistics are float32 in both, in the same order of operations).

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood import PEDM, ResidualDetector
    >>> g = torch.Generator().manual_seed(0)
    >>> s, a = torch.randn(6, 40, 2, generator=g), torch.randn(6, 40, 1, generator=g)
    >>> td = TensorDict({"observation": s, "action": a, "next": {"observation": s + a}}, [6, 40])
    >>> monitor = ResidualDetector(PEDM.fit(td, hidden=(8,), max_epochs=2, progress=False)).fit(td)
    >>> step = monitor.step_scorer(torch.Size([]), backend="numpy")
    >>> score, state = step(s[0, 0], a[0, 0], td["next", "observation"][0, 0], None)
    >>> torch.allclose(score, monitor.score(td[:1, :1])[0, 0], rtol=1e-4)
    True
"""
from __future__ import annotations

import numpy as np
import torch

from torchrl_ood.detectors.residual import _R, _SCALARS, _TINY, MAX_INPUT_Z

__all__ = ["numpy_residual_scorer"]


def _softplus(x: np.ndarray) -> np.ndarray:
    return np.logaddexp(0.0, x)


def numpy_residual_scorer(detector, n: int, batch: torch.Size):
    """``step(observation, action, next_observation, state) -> (score [*batch], state [*batch, F, 1 + A])`` of a
    fitted CPU :class:`~torchrl_ood.detectors.residual.ResidualDetector`, for finite float32 inputs (the
    ``OODTransform`` preconditions, see :meth:`~torchrl_ood.detectors.base.OODDetector.step_scorer`)."""
    b = detector.base
    params, bounds = detector._ensemble64()
    first = np.concatenate(list(params[0][0].numpy()), -1)  # [in, M * H]: every member's first layer, one product
    first_bias = params[0][1].numpy().reshape(-1)
    members, width = params[0][0].shape[0], params[0][0].shape[-1]
    layers = [([*w.numpy()], [*bias.numpy()]) for w, bias in params[1:]]  # per member: float64 stacked matmuls
    # do not reach BLAS in numpy (289 us for 5 x [2, 200] @ [200, 200] against 62 us for five dgemm calls)
    max_lv, min_lv = (t.numpy() for t in bounds) if bounds is not None else (None, None)
    d, action = b.observation_dim_, "action" in detector.statistics
    delta_mean, delta_std = b.delta_mean.double().numpy(), b.delta_std.double().numpy()
    motion_offset = delta_mean / delta_std
    in_mean, in_std = b.input_mean.double().numpy(), b.input_std.double().numpy()
    mu = detector.residual_mean_.double().numpy()
    inv_l_t = np.ascontiguousarray(torch.linalg.inv(detector.residual_cholesky_.double()).numpy().T)
    weights = np.array([1.0, *detector.smoothing], dtype=np.float32)
    keep, smoothed = (1.0 - weights).astype(np.float32), weights < 1.0
    clip = detector.clip
    scalar_mean, scalar_scale = detector.scalar_mean_.double().numpy(), detector.scalar_scale_.numpy()
    precision = detector.mewma_precision_.numpy()
    location, scale = (t.numpy() for t in detector.gumbel_.unbind(-1))
    scalar_rows = [i for i, name in enumerate(_SCALARS) if name in detector.statistics]
    use_step, use_mewma = "step" in detector.statistics, "mewma" in detector.statistics
    zero_action = np.zeros((n, b.action_dim_))

    def residuals(obs: np.ndarray, act: np.ndarray, nxt: np.ndarray) -> np.ndarray:
        x = np.concatenate([obs, act], -1)
        h = np.concatenate([x, np.concatenate([obs, zero_action], -1)]) if action else x
        h = h @ first + first_bias
        h = [g / (1.0 + np.exp(-g)) for g in h.reshape(len(h), members, width).transpose(1, 0, 2)]  # SiLU
        for i, (w, bias) in enumerate(layers):
            h = [g @ wm + bm for g, wm, bm in zip(h, w, bias)]
            if i < len(layers) - 1:
                h = [g / (1.0 + np.exp(-g)) for g in h]
        out = np.stack(h)  # [M, rows, 2 D]
        mean = out[..., :d]
        if max_lv is None:
            var = np.zeros_like(mean[:, :n])
        else:
            logvar = max_lv - _softplus(max_lv - out[..., d:])
            var = np.exp(min_lv + _softplus(logvar - min_lv))[:, :n]
        m = mean[:, :n].mean(0)
        sd = np.maximum(np.sqrt(var.mean(0) + mean[:, :n].var(0)), _TINY)
        w = ((nxt - obs - delta_mean) / delta_std - m) / sd
        effect = (m - mean[:, n:].mean(0)) / sd if action else np.zeros_like(w)
        r = (w - mu) @ inv_l_t
        u = np.stack([(m + motion_offset) / sd, effect], -2) @ inv_l_t  # [n, 2, D]
        projections = (r[:, None, :] * u).sum(-1) / np.maximum(np.sqrt((u * u).sum(-1)), _TINY)
        scalars = np.concatenate([(r * r).mean(-1, keepdims=True), projections], -1) - scalar_mean
        z = np.concatenate([scalars, r], -1).astype(np.float32)
        far = (np.abs((x - in_mean) / in_std) > MAX_INPUT_Z).any(-1)
        bad = far | ~np.isfinite(z).all(-1) | ~np.isfinite(m).all(-1) | ~np.isfinite(sd).all(-1)
        z[bad] = np.inf
        return z

    def statistics(state: np.ndarray) -> np.ndarray:
        r = state[:, _R:, :]
        out = [(r[:, :, 0] ** 2).mean(-1, keepdims=True)] if use_step else []
        out += [(state[:, i, 1:] / scalar_scale[i]) ** 2 for i in scalar_rows]
        if use_mewma:
            e = r[:, :, 1:]  # [n, D, A]
            quad = np.stack([((e[:, :, a] @ p) * e[:, :, a]).sum(-1) for a, p in enumerate(precision)], -1)
            out.append(np.maximum(quad, 0.0) / d)
        return (np.log1p(np.concatenate(out, -1)) - location) / scale

    def step(observation, action_, next_observation, state=None):
        obs = observation.reshape(n, -1).numpy().astype(np.float64)
        z = residuals(obs, action_.reshape(n, -1).numpy().astype(np.float64),
                      next_observation.reshape(n, -1).numpy().astype(np.float64))
        prev = np.zeros((n, _R + d, len(weights)), np.float32) if state is None else \
            state.reshape(n, _R + d, len(weights)).numpy()
        bad = ~np.isfinite(z).all(-1) | np.isinf(prev).reshape(n, -1).any(-1)
        zz = np.repeat(z[:, :, None], len(weights), -1)
        if clip is not None:
            zz = np.where(smoothed, np.clip(zz, -clip, clip), zz)
        new = keep * prev + weights * zz
        new[bad] = np.inf
        stats = statistics(new)
        stats[bad] = np.inf
        score = torch.from_numpy(stats.max(-1).astype(np.float32))
        return score.reshape(batch), torch.from_numpy(new).reshape(*batch, _R + d, len(weights))

    return step
