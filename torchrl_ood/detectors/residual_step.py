"""The ResidualDetector's single-step scorer in numpy (``ResidualDetector.step_scorer(batch, backend="numpy")``).

One env step scores one transition per sub-env. The arithmetic is the batched score's (:mod:`.residual`); what
costs at this size is the number of calls, so every array is prepared once, when the scorer is built, and a step
is a fixed sequence of about 60 numpy calls on arrays of a few dozen numbers (5 more per further hidden layer),
most into buffers allocated here:

- **forward**: the rows (s, a) and (s, 0) in one pass through all members, in float64 (the residuals cancel, see
  ``ResidualDetector._ensemble64``): the first layer of every member as one [in + 1, M·H] product with its bias
  as the last row; the layers before a SiLU halved, since silu(2y) = y + y·tanh(y); the head's mean predicting
  (s' − s) / σ_Δ (the motion offset folded into its bias) and its log-variance bound in closed form,
  exp(lo + softplus(hi − softplus(hi − raw) − lo)) = e^lo + 1 / (e^−hi + e^−raw);
- **features**: the model-whitened residual, predicted motion and predicted action effect as the three rows of
  one [3, D] block per sub-env, whitened by one product with L^-T; their Gram matrix gives |r|², both
  projections and both direction norms at once;
- **statistics**: one EWMA update of the float32 state (the batched path's operations in the same order, so the
  state is the same), then every statistic as a squared norm of one product of the flat state with a factor
  matrix (|r|²/D, (x / spread)², E^T S^-1 E / D = |C^T E|² / D with S^-1 = C C^T), summed per statistic by a
  0/1 matrix; the same product also gives each candidate's attribution (L E per dimension over its nominal
  spread), so attribution costs a selection and a normalisation.

A step the model cannot judge (NaN / inf in s, a or s', an input beyond :data:`MAX_INPUT_Z`, a non-finite
prediction, a latched state) is found by three reductions over all sub-envs (s and a before the forward, the
residual with the spread, the features; the state only when it is not the one returned by the last step), then
computed again row by row as in the batched path, floating-point warnings off. So the scorer takes any float32
inputs (``checks_inputs``) and ``OODTransform`` checks no input itself.

Equal to :meth:`ResidualDetector.score` within ``SCORE_TOLERANCE``: the float64 part rounds in another order; the
EWMA state is float32 in both, in the same order of operations; the statistics are evaluated in float64 here and
in float32 there.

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

import math

import numpy as np
import torch

__all__ = ["MAX_INPUT_Z", "NumpyResidualStep", "numpy_residual_scorer"]

_SCALARS = ("magnitude", "motion", "action")  # the per-step features before r (rows of the EWMA state)
_R = len(_SCALARS)
_TINY = 1e-6
#: An input (s or a) farther than this many training standard deviations from the training mean scores +inf:
#: the model cannot judge it (no sensor or actuator reading is nominal a million standard deviations out).
MAX_INPUT_Z = 1e6


def numpy_residual_scorer(detector, n: int, batch: torch.Size) -> NumpyResidualStep:
    """``step(observation, action, next_observation, state) -> (score [*batch], state [*batch, F, 1 + A])`` of a
    fitted CPU :class:`~torchrl_ood.detectors.residual.ResidualDetector`, for float32 inputs: a transition with
    NaN / inf scores +inf and latches, as in ``score_step`` (``checks_inputs``, see
    :meth:`~torchrl_ood.detectors.base.OODDetector.step_scorer`)."""
    return NumpyResidualStep(detector, n, batch)


class NumpyResidualStep:
    """The prepared arrays and buffers of one detector and the step that uses them (see the module docstring).

    Example:
        >>> from torchrl_ood.detectors.residual_step import NumpyResidualStep
        >>> NumpyResidualStep.checks_inputs  # NaN / inf inputs score +inf here, as in score_step
        True
    """

    checks_inputs = True  # see OODDetector.step_scorer: OODTransform skips its own check of the inputs

    def __init__(self, detector, n: int, batch: torch.Size):
        from torchrl_ood.detectors import step_kernels  # numba: imported when a scorer is built, not with the package

        self.detector, self.n, self.batch, self._kernel = detector, n, batch, step_kernels.residual_step
        self.arrays = (*self._forward_arrays(detector, n, step_kernels), *self._feature_arrays(detector, n),
                       *self._statistic_arrays(detector, n))
        if self._attributes:  # (state, attribution) of the last step, computed with its score (OODTransform reads it)
            self.last_attribution: tuple[torch.Tensor | None, torch.Tensor | None] = (None, None)

    def _forward_arrays(self, detector, n: int, step_kernels) -> tuple:
        """The ensemble's layers in float64 as the kernel takes them (:func:`~.step_kernels.ensemble_arrays`,
        the head's mean predicting (s' - s) / sd_delta), the rows' buffer and the log-variance bound's terms."""
        b = detector.base
        (params, bounds), d = detector._ensemble64(), b.observation_dim_
        rows = 2 * n if "action" in detector.statistics else n  # (s, a), then (s, 0)
        # a single env: float32 weights (their values are float32's) read by loops that accumulate in float64,
        # half the memory traffic of float64 weights (the env's step and the policy evict them between two steps);
        # sub-envs: float64 weights and BLAS, whose products over more rows outrun the loops
        layers = step_kernels.ensemble_arrays(params, rows, np.float64, np.float32 if n == 1 else np.float64)
        layers[4][:, :d] += (b.delta_mean / b.delta_std).double().numpy()  # the head's bias
        x = np.zeros((rows, layers[0].shape[0]))
        x[:, -1] = 1.0
        self.d = d
        return (x, *layers, b.input_mean.double().numpy(), 1.0 / (MAX_INPUT_Z * b.input_std.double().numpy()),
                np.empty(n, np.bool_), step_kernels.variance_terms(bounds, params[0][0].shape[0], d))

    def _feature_arrays(self, detector, n: int) -> tuple:
        """The whitening (mu, L^-T), the target's scale and the scalars' nominal means; the features' buffer."""
        inv_l_t = np.ascontiguousarray(torch.linalg.inv(detector.residual_cholesky_.double()).numpy().T)
        return (1.0 / detector.base.delta_std.double().numpy(), detector.residual_mean_.double().numpy(), inv_l_t,
                detector.scalar_mean_.double().numpy(), np.empty((n, _R + self.d), np.float32))

    def _statistic_arrays(self, detector, n: int) -> tuple:
        """The EWMA's float32 weights; each statistic's index, the scalars' spreads, the MEWMAs' factors and the
        Gumbel laws (see :func:`~.step_kernels._statistics`); the attribution's candidates and its map L E."""
        d, a, names = self.d, len(detector.smoothing), detector.statistic_names
        weights = np.array([1.0, *detector.smoothing], dtype=np.float32)
        clip = np.float32(np.inf if detector.clip is None else detector.clip)
        at = np.full((5, max(a, 1)), -1, np.int64)
        if "step" in names:
            at[0, 0] = names.index("step")
        for q, name in enumerate(_SCALARS):
            for k, w in enumerate(detector.smoothing):
                at[1 + q, k] = names.index(f"{name}@{w:g}") if name in detector.statistics else -1
        roots = np.zeros((a, d, d))
        if "mewma" in detector.statistics:
            for k, (w, p) in enumerate(zip(detector.smoothing, detector.mewma_precision_.double())):
                # E^T P E = |C^T E|² with C C^T the symmetric part of P (eigenvalues below 0, rounding, as 0)
                values, vectors = torch.linalg.eigh((p + p.T) / 2)
                roots[k] = (vectors * values.clamp_min(0.0).sqrt()).numpy() / math.sqrt(d)
                at[4, k] = names.index(f"mewma@{w:g}")
        chol = detector.residual_cholesky_.double()
        per_dim = np.ascontiguousarray((chol / chol.square().sum(-1, keepdim=True).sqrt()).T.numpy())  # [D, D]
        self._attributes = detector.supports_attribution
        candidates = ([(0, at[0, 0])] if "step" in names else []) + [(1 + k, at[4, k]) for k in range(a) if at[4, k] >= 0]
        self.rows_shape, self.state_shape = (n, _R + d, 1 + a), (*self.batch, _R + d, 1 + a)
        self.zeros, self.no_shares, self.shares_shape = np.zeros(self.rows_shape, np.float32), \
            np.empty((n, d), np.float32), (*self.batch, d)
        self._last = (None, None)  # the state returned by the last step, as a tensor and as the kernel's array
        return (weights, 1.0 - weights, clip, at, 1.0 / detector.scalar_scale_.double().numpy(), roots,
                detector.gumbel_.double().numpy().T.copy(), np.empty((n, len(names))), np.empty(d),
                np.array(candidates, np.int64).reshape(-1, 2).T.copy(), per_dim)

    def __call__(self, observation, action, next_observation, state=None):
        n, rows = self.n, self.rows_shape
        if state is None:
            prev = self.zeros
        else:  # the state this scorer returned last is its own array already
            prev = self._last[1] if state is self._last[0] else state.numpy().reshape(rows)
        new, score = np.empty(rows, np.float32), np.empty(n, np.float32)
        shares = np.empty((n, self.d), np.float32) if self._attributes else self.no_shares
        self._kernel(observation.numpy().reshape(n, -1), action.detach().numpy().reshape(n, -1),
                     next_observation.numpy().reshape(n, -1), prev, self.arrays, new, score, shares)
        state = torch.from_numpy(new.reshape(self.state_shape))
        self._last = state, new
        if self._attributes:
            self.last_attribution = state, torch.from_numpy(shares.reshape(self.shares_shape))
        return torch.from_numpy(score.reshape(self.batch)), state
