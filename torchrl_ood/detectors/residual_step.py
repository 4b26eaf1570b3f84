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

__all__ = ["MAX_INPUT_Z", "NumpyResidualStep", "numpy_residual_scorer"]

_SCALARS = ("magnitude", "motion", "action")  # the per-step features before r (rows of the EWMA state)
_R = len(_SCALARS)
_TINY = 1e-6
#: An input (s or a) farther than this many training standard deviations from the training mean scores +inf:
#: the model cannot judge it (no sensor or actuator reading is nominal a million standard deviations out).
MAX_INPUT_Z = 1e6


def _softplus(x: np.ndarray) -> np.ndarray:
    return np.logaddexp(0.0, x)


def numpy_residual_scorer(detector, n: int, batch: torch.Size) -> NumpyResidualStep:
    """``step(observation, action, next_observation, state) -> (score [*batch], state [*batch, F, 1 + A])`` of a
    fitted CPU :class:`~torchrl_ood.detectors.residual.ResidualDetector`, for finite float32 inputs (the
    ``OODTransform`` preconditions, see :meth:`~torchrl_ood.detectors.base.OODDetector.step_scorer`)."""
    return NumpyResidualStep(detector, n, batch)


class NumpyResidualStep:
    """The prepared numpy arrays of one detector and the step that uses them (see the module docstring).

    Example:
        >>> from torchrl_ood.detectors.residual_step import NumpyResidualStep
        >>> callable(NumpyResidualStep.__call__)
        True
    """

    def __init__(self, detector, n: int, batch: torch.Size):
        b = detector.base
        params, bounds = detector._ensemble64()
        self.n, self.batch, self.d, self.action = n, batch, b.observation_dim_, "action" in detector.statistics
        # every member's first layer as one [in, M * H] product; the further layers one dgemm per member: float64
        # stacked matmuls do not reach BLAS in numpy (289 us for 5 x [2, 200] @ [200, 200], 62 us as five calls)
        self.first = np.concatenate(list(params[0][0].numpy()), -1)
        self.first_bias = params[0][1].numpy().reshape(-1)
        self.members, self.width = params[0][0].shape[0], params[0][0].shape[-1]
        self.layers = [([*w.numpy()], [*bias.numpy()]) for w, bias in params[1:]]
        self.bounds = None if bounds is None else tuple(t.numpy() for t in bounds)
        self.delta_mean, self.delta_std = b.delta_mean.double().numpy(), b.delta_std.double().numpy()
        self.motion_offset = self.delta_mean / self.delta_std  # predicted motion = m + this (normalised units)
        self.in_mean, self.in_std = b.input_mean.double().numpy(), b.input_std.double().numpy()
        self.mu = detector.residual_mean_.double().numpy()
        self.inv_l_t = np.ascontiguousarray(torch.linalg.inv(detector.residual_cholesky_.double()).numpy().T)
        self.weights = np.array([1.0, *detector.smoothing], dtype=np.float32)
        self.keep, self.smoothed, self.clip = (1.0 - self.weights).astype(np.float32), self.weights < 1.0, detector.clip
        self.scalar_mean = detector.scalar_mean_.double().numpy()
        self.scalar_scale, self.precision = detector.scalar_scale_.numpy(), detector.mewma_precision_.numpy()
        self.location, self.scale = (t.numpy() for t in detector.gumbel_.unbind(-1))
        self.scalar_rows = [i for i, name in enumerate(_SCALARS) if name in detector.statistics]
        self.use_step, self.use_mewma = "step" in detector.statistics, "mewma" in detector.statistics
        self.zero_action = np.zeros((n, b.action_dim_))
        self.detector, self.attribution = detector, detector.supports_attribution
        if self.attribution:  # the statistics and state columns that state_attribution chooses between
            names = detector.statistic_names
            pairs = ([(0, names.index("step"))] if self.use_step else []) + (
                [(1 + a, names.index(f"mewma@{w:g}")) for a, w in enumerate(detector.smoothing)] if self.use_mewma
                else [])
            self.attribution_columns, self.attribution_stats = (np.array(x) for x in zip(*pairs))
            self.rows, self.residual_rows = np.arange(n)[:, None], np.arange(_R, _R + self.d)[None, :]
            chol = detector.residual_cholesky_.float()
            self.chol_t, self.dim_scale = chol.T.contiguous().numpy(), chol.square().sum(-1).sqrt().numpy()

    def _forward(self, obs: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Members' mean [M, rows, D] and the variance of the first n rows [M, n, D] at (s, a) (and (s, 0))."""
        h = np.concatenate([x, np.concatenate([obs, self.zero_action], -1)]) if self.action else x
        h = h @ self.first + self.first_bias
        h = [g / (1.0 + np.exp(-g)) for g in h.reshape(len(h), self.members, self.width).transpose(1, 0, 2)]
        for i, (w, bias) in enumerate(self.layers):
            h = [g @ wm + bm for g, wm, bm in zip(h, w, bias)]
            if i < len(self.layers) - 1:
                h = [g / (1.0 + np.exp(-g)) for g in h]  # SiLU
        out = np.stack(h)
        mean, d, n = out[..., :self.d], self.d, self.n
        if self.bounds is None:
            return mean, np.zeros_like(mean[:, :n])
        max_lv, min_lv = self.bounds
        logvar = max_lv - _softplus(max_lv - out[..., d:])
        return mean, np.exp(min_lv + _softplus(logvar - min_lv))[:, :n]

    def _features(self, obs: np.ndarray, act: np.ndarray, nxt: np.ndarray) -> np.ndarray:
        """The per-step features [n, 3 + D] (float32), +inf on rows the model cannot judge."""
        n, x = self.n, np.concatenate([obs, act], -1)
        mean, var = self._forward(obs, x)
        m = mean[:, :n].mean(0)
        sd = np.maximum(np.sqrt(var.mean(0) + mean[:, :n].var(0)), _TINY)
        w = ((nxt - obs - self.delta_mean) / self.delta_std - m) / sd
        effect = (m - mean[:, n:].mean(0)) / sd if self.action else np.zeros_like(w)
        r = (w - self.mu) @ self.inv_l_t
        u = np.stack([(m + self.motion_offset) / sd, effect], -2) @ self.inv_l_t  # [n, 2, D]
        projections = (r[:, None, :] * u).sum(-1) / np.maximum(np.sqrt((u * u).sum(-1)), _TINY)
        scalars = np.concatenate([(r * r).mean(-1, keepdims=True), projections], -1) - self.scalar_mean
        z = np.concatenate([scalars, r], -1).astype(np.float32)
        far = (np.abs((x - self.in_mean) / self.in_std) > MAX_INPUT_Z).any(-1)
        z[far | ~np.isfinite(z).all(-1) | ~np.isfinite(m).all(-1) | ~np.isfinite(sd).all(-1)] = np.inf
        return z

    def _statistics(self, state: np.ndarray) -> np.ndarray:
        r = state[:, _R:, :]
        out = [(r[:, :, 0] ** 2).mean(-1, keepdims=True)] if self.use_step else []
        out += [(state[:, i, 1:] / self.scalar_scale[i]) ** 2 for i in self.scalar_rows]
        if self.use_mewma:
            e = r[:, :, 1:]  # [n, D, A]
            quad = np.stack([((e[:, :, a] @ p) * e[:, :, a]).sum(-1) for a, p in enumerate(self.precision)], -1)
            out.append(np.maximum(quad, 0.0) / self.d)
        return (np.log1p(np.concatenate(out, -1)) - self.location) / self.scale

    def __call__(self, observation, action, next_observation, state=None):
        n, width = self.n, (_R + self.d, len(self.weights))
        obs = observation.reshape(n, -1).numpy().astype(np.float64)
        z = self._features(obs, action.reshape(n, -1).numpy().astype(np.float64),
                           next_observation.reshape(n, -1).numpy().astype(np.float64))
        prev = np.zeros((n, *width), np.float32) if state is None else state.reshape(n, *width).numpy()
        bad = ~np.isfinite(z).all(-1) | np.isinf(prev).reshape(n, -1).any(-1)
        steps = np.repeat(z[:, :, None], len(self.weights), -1)
        if self.clip is not None:  # the smoothed statistics see bounded steps; column 0 the raw value
            steps = np.where(self.smoothed, np.clip(steps, -self.clip, self.clip), steps)
        new = self.keep * prev + self.weights * steps
        new[bad] = np.inf
        stats = self._statistics(new)
        stats[bad] = np.inf
        score = torch.from_numpy(stats.max(-1).astype(np.float32))
        state = torch.from_numpy(new).reshape(*self.batch, *width)
        if self.attribution:
            self.detector._last_attribution = state, self._attribute(new, stats, bad)
        return score.reshape(self.batch), state

    def _attribute(self, state: np.ndarray, stats: np.ndarray, bad: np.ndarray) -> torch.Tensor:
        """:meth:`ResidualDetector.state_attribution` of the state just computed, from its statistics."""
        d = self.d
        best = np.nan_to_num(stats[:, self.attribution_stats], nan=0.0, posinf=0.0).argmax(-1)
        r = state[self.rows, self.residual_rows, self.attribution_columns[best][:, None]]
        per_dim = ((r @ self.chol_t) / self.dim_scale) ** 2
        per_dim[bad | ~np.isfinite(per_dim).all(-1)] = 1.0
        total = per_dim.sum(-1, keepdims=True)
        shares = np.where(total > 0, per_dim / np.maximum(total, 1e-30), np.float32(1.0 / d)).astype(np.float32)
        return torch.from_numpy(shares).reshape(*self.batch, d)
