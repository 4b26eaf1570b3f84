"""The ResidualDetector's single-step scorer on CPU (``ResidualDetector.step_scorer(batch, backend="numpy")``).

One env step scores one transition per sub-env. The arithmetic is the batched score's (:mod:`.residual`); what
costs at this size is the number of calls, so every array is prepared once, when the scorer is built, and a step
is one call of the compiled :func:`~torchrl_ood.detectors.step_kernels.residual_step` (numba) on numpy views of
the inputs, plus the outputs' allocations:

- **forward**: the rows (s, a) and (s, 0) through all members in float64 (the residuals cancel, see
  ``ResidualDetector._ensemble64``), the first layer of every member as one [in + 1, M·H] product with its bias as
  the last row, the head's mean predicting (s' − s) / σ_Δ, its log-variance bound in closed form. A single env
  reads the weights as float32 (their values are float32's: exact) in loops that accumulate in float64: half the
  memory traffic of float64 weights, which the env's step and the policy evict from the caches between two steps
  (5 × 4 × 200: 2.6 MB instead of 5.3 MB); sub-envs multiply float64 weights with BLAS;
- **features**: the model-whitened residual, predicted motion and predicted action effect, whitened with L^-T;
  |r|², the projections and the direction norms;
- **statistics**: one EWMA update of the float32 state (the batched path's operations in the same order, so the
  state is the same), then each statistic directly (|r|²/D, (E / spread)², |C^T E|² / D with S^-1 = C C^T) and the
  attribution of the candidate whose statistic is largest (L E per dimension over its nominal spread), kept as
  ``last_attribution`` for ``OODTransform``.

A step the model cannot judge (NaN / inf in s, a or s', an input beyond :data:`MAX_INPUT_Z`, a non-finite
prediction, a latched state) is judged per sub-env inside the kernel: its features are +inf and its state latches,
as in the batched path, without floating-point warnings. So the scorer takes any float32 inputs
(``checks_inputs``) and ``OODTransform`` checks no input itself.

Equal to :meth:`ResidualDetector.score` within ``SCORE_TOLERANCE``: the float64 part rounds in another order; the
EWMA state is float32 in both, in the same order of operations; the statistics are evaluated in float64 here and
in float32 there.

Why compiled, measured (one scorer call in a tight loop, thread CPU time, median of 7 blocks, 1 thread, the
candidates interleaved in one process on an AMD EPYC 2-core machine shared with two trainings, load 2.4–2.5; µs
per step):

===========================================  ==========  ===========  ============  ==============
scorer                                       1 × 16      1 × 16,      5 × 4 × 200   5 × 4 × 200,
                                                         8 sub-envs                 8 sub-envs
===========================================  ==========  ===========  ============  ==============
``"torch"``                                  731         793          1789          3387
numpy, hand-fused (~60 calls, main 0914a1d)  96          138          368           1334
compiled (this module)                       16          39           268           1580
===========================================  ==========  ===========  ============  ==============

Between runs on that machine the 8-sub-env paper-size row moved by more than the difference (another run: 954
compiled, 1211 hand-fused): there both spend their time in the same float64 BLAS products. The single-env
paper-size step's float32-weight loops are slower than float64 BLAS in a tight loop (268 against 186–215) but
faster in a rollout, where the weights come from memory: through ``OODTransform`` on HalfCheetah-v5, in one
process at load 2.8, +0.52 ms per step against +0.93 ms.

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

from torchrl_ood.detectors.pedm_step import step_kernels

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
        kernels = step_kernels()
        self.detector, self.n, self.batch, self._kernel = detector, n, batch, kernels.residual_step
        self.arrays = (*self._forward_arrays(detector, n, kernels), *self._feature_arrays(detector, n),
                       *self._statistic_arrays(detector, n))
        if self._attributes:  # (state, attribution) of the last step, computed with its score (OODTransform reads it)
            self.last_attribution: tuple[torch.Tensor | None, torch.Tensor | None] = (None, None)

    def _forward_arrays(self, detector, n: int, kernels) -> tuple:
        """The ensemble's layers in float64 as the kernel takes them (:func:`~.step_kernels.ensemble_arrays`,
        the head's mean predicting (s' - s) / sd_delta), the rows' buffer and the log-variance bound's terms."""
        b = detector.base
        (params, bounds), d = detector._ensemble64(), b.observation_dim_
        rows = 2 * n if "action" in detector.statistics else n  # (s, a), then (s, 0)
        # a single env: float32 weights (their values are float32's) read by loops that accumulate in float64,
        # half the memory traffic of float64 weights (the env's step and the policy evict them between two steps);
        # sub-envs: float64 weights and BLAS, whose products over more rows outrun the loops
        layers = kernels.ensemble_arrays(params, rows, np.float64, np.float32 if n == 1 else np.float64)
        layers[4][:, :d] += (b.delta_mean / b.delta_std).double().numpy()  # the head's bias
        x = np.zeros((rows, layers[0].shape[0]))
        x[:, -1] = 1.0
        self.d = d
        return (x, *layers, b.input_mean.double().numpy(), 1.0 / (MAX_INPUT_Z * b.input_std.double().numpy()),
                np.empty(n, np.bool_), kernels.variance_terms(bounds, params[0][0].shape[0], d))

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
        candidates = [(0, at[0, 0])] if "step" in names else []
        candidates += [(1 + k, at[4, k]) for k in range(a) if at[4, k] >= 0]  # (state column, statistic)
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
