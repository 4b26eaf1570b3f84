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
_EXP_CAP = 40.0  # -raw is capped at 40 - lo: beyond it 1 / e^-raw is below float64 rounding of e^lo


def numpy_residual_scorer(detector, n: int, batch: torch.Size) -> NumpyResidualStep:
    """``step(observation, action, next_observation, state) -> (score [*batch], state [*batch, F, 1 + A])`` of a
    fitted CPU :class:`~torchrl_ood.detectors.residual.ResidualDetector`, for float32 inputs: a transition with
    NaN / inf scores +inf and latches, as in ``score_step`` (``checks_inputs``, see
    :meth:`~torchrl_ood.detectors.base.OODDetector.step_scorer`)."""
    return NumpyResidualStep(detector, n, batch)


def _silu_of_double(y: np.ndarray, t: np.ndarray) -> None:
    """silu(2y) = y + y·tanh(y), in place in ``y`` (``t``: a buffer of its shape)."""
    np.tanh(y, out=t)
    np.multiply(t, y, out=t)
    np.add(y, t, out=y)


class NumpyResidualStep:
    """The prepared arrays and buffers of one detector and the step that uses them (see the module docstring).

    Example:
        >>> from torchrl_ood.detectors.residual_step import NumpyResidualStep
        >>> NumpyResidualStep.checks_inputs  # NaN / inf inputs score +inf here, as in score_step
        True
    """

    checks_inputs = True  # see OODDetector.step_scorer: OODTransform skips its own check of the inputs

    def __init__(self, detector, n: int, batch: torch.Size):
        self.detector, self.n, self.batch = detector, n, batch
        self._prepare_forward(detector, n)
        self._prepare_features(detector, n)
        self._prepare_statistics(detector, n)

    # ----------------------------------------------------------------------------------------- preparation
    def _prepare_forward(self, detector, n: int) -> None:
        b = detector.base
        (params, bounds), d = detector._ensemble64(), b.observation_dim_
        self.d, self.action = d, "action" in detector.statistics
        rows = 2 * n if self.action else n  # (s, a), then (s, 0)
        weight, bias = params[0]
        members, width = weight.shape[0], weight.shape[-1]
        first = torch.cat([weight, bias], 1).permute(1, 0, 2).reshape(-1, members * width)  # [in + 1, M·H]
        head_w, head_b = (t.clone() for t in params[-1])
        head_b[..., :d] += (b.delta_mean / b.delta_std).double()
        if bounds is not None:  # negated log-variance columns: e^-raw directly
            head_w[..., d:], head_b[..., d:] = -head_w[..., d:], -head_b[..., d:]
            hi, lo = bounds
            self.var_terms = (np.exp(-hi.numpy()), np.exp(lo.numpy()), np.minimum(_EXP_CAP - lo.numpy(), 700.0))
        self.bounded = bounds is not None
        self.first = (0.5 * first).numpy()
        self.x = np.zeros((rows, first.shape[0]))  # [s, a, 1] rows, then [s, 0, 1]
        self.x[:, -1] = 1.0
        self.x_obs, self.x_act, self.x_in = self.x[:n, :d], self.x[:n, d:-1], self.x[:n, :-1]
        self.x_states = self.x.reshape(rows // n, n, -1)[..., :d]  # s in both row groups: one copy
        self.h0, self.t0 = np.empty((rows, members * width)), np.empty((rows, members * width))
        layers, h = [], self.h0.reshape(rows, members, width).transpose(1, 0, 2)
        for i, (w, bias) in enumerate([*params[1:-1], (head_w, head_b)]):
            hidden = i < len(params) - 2
            scale = 0.5 if hidden else 1.0
            y = np.empty((members, rows, w.shape[-1]))
            layers.append((h, (scale * w).numpy(), (scale * bias).numpy(), y, np.empty_like(y) if hidden else None))
            h = y
        self.layers, self.members = layers, members
        self.mean, self.member_var = h[..., :d], h[:, :n, d:]  # [M, rows, D], [M, n, D]
        self.mean_a, self.mean_rows = self.mean[:, :n], self.mean.reshape(members, rows // n, n, d)
        self.dev, self.var = np.empty((members, n, d)), np.empty((n, d))

    def _prepare_features(self, detector, n: int) -> None:
        b, d = detector.base, self.d
        self.inv_std = 1.0 / b.delta_std.double().numpy()
        self.mu = detector.residual_mean_.double().numpy()
        self.inv_l_t = np.ascontiguousarray(torch.linalg.inv(detector.residual_cholesky_.double()).numpy().T)
        # per sub-env the rows w − mu, predicted motion, predicted action effect (each over sqrt(v)), whitened
        self.blocks, self.whitened, self.gram = np.zeros((n, 3, d)), np.empty((n, 3, d)), np.empty((n, 3, 3))
        self.w, self.motion, self.effect = self.blocks[:, 0], self.blocks[:, 1], self.blocks[:, 2]
        # the forward writes the members' mean at (s, a) as the motion row, at (s, 0) as the effect row
        self.mixture, self.m = self.blocks[:, 1:3 if self.action else 2].transpose(1, 0, 2), self.motion
        self.sd_column, self.r, self.whitened_t = self.var[:, None], self.whitened[:, 0], self.whitened.mT
        self.gram_r, self.gram_diagonal = self.gram[:, 0], self.gram.reshape(n, 9)[:, 4::4]  # r·[r, u, u], |u|²
        self.norms = np.full((n, 3), float(d))  # column 0 stays D: |r|² / D; then the direction norms
        self.direction_norms, self.quotients = self.norms[:, 1:], np.empty((n, 3))
        self.scalar_mean = detector.scalar_mean_.double().numpy()
        # the features are written where the EWMA reads them: column 0 (the newest step) of its step buffer
        self.steps = np.empty((n, _R + d, 1 + len(detector.smoothing)), np.float32)
        self.features, self.features_column = self.steps[..., 0], self.steps[..., :1]
        self.z_scalars, self.z_r = self.features[:, :_R], self.features[:, _R:]
        self.in_mean = b.input_mean.double().numpy()
        self.in_scale = 1.0 / (MAX_INPUT_Z * b.input_std.double().numpy())
        self.input_z = np.empty((n, self.in_mean.shape[-1]))  # |x − mean| in units of MAX_INPUT_Z stds

    def _prepare_statistics(self, detector, n: int) -> None:
        d, a = self.d, len(detector.smoothing)
        f, c = _R + d, 1 + a
        weights = np.array([1.0, *detector.smoothing], dtype=np.float32)
        self.weights, self.keep, self.clip = weights, (1.0 - weights).astype(np.float32), detector.clip
        self.steps_smoothed, self.zeros = self.steps[..., 1:], np.zeros((n, f, c), np.float32)
        # factor columns: statistic j = |state · factor_j|², summed over its columns by the 0/1 matrix `sums`
        index = np.arange(f * c).reshape(f, c)  # the flat state's index of (feature, column)
        factors, owners = [], []
        names = detector.statistic_names

        def add(rows: np.ndarray, matrix: np.ndarray, owner: int | None):
            block = np.zeros((f * c, matrix.shape[-1]))
            block[rows] = matrix
            factors.append(block)
            owners.extend([owner] * matrix.shape[-1])

        if "step" in detector.statistics:
            add(index[_R:, 0], np.eye(d) / math.sqrt(d), names.index("step"))
        scale = detector.scalar_scale_.double().numpy()
        for i, name in enumerate(_SCALARS):
            if name in detector.statistics:
                for k, w in enumerate(detector.smoothing):
                    add(index[i, 1 + k], np.array([[1.0 / scale[i, k]]]), names.index(f"{name}@{w:g}"))
        if "mewma" in detector.statistics:
            for k, (w, p) in enumerate(zip(detector.smoothing, detector.mewma_precision_.double())):
                # E^T P E = |C^T E|² with C C^T the symmetric part of P (eigenvalues below 0, rounding, as 0)
                values, vectors = torch.linalg.eigh((p + p.T) / 2)
                root = (vectors * values.clamp_min(0.0).sqrt()).numpy()
                add(index[_R:, 1 + k], root / math.sqrt(d), names.index(f"mewma@{w:g}"))
        statistic_columns = len(owners)
        self.attribution = detector.supports_attribution
        if self.attribution:  # each candidate residual E as L E per dimension over its nominal spread
            chol = detector.residual_cholesky_.double()
            per_dim = (chol / chol.square().sum(-1, keepdim=True).sqrt()).T.numpy()  # [D(in), D(out)]
            candidates = ([(0, "step")] if "step" in detector.statistics else []) + (
                [(1 + k, f"mewma@{w:g}") for k, w in enumerate(detector.smoothing)]
                if "mewma" in detector.statistics else [])
            for column, _ in candidates:
                add(index[_R:, column], per_dim, None)
            self.candidate_stats = np.array([names.index(name) for _, name in candidates])
            self.rows = np.arange(n)
        self.factor = np.concatenate(factors, -1)
        self.sums = np.zeros((statistic_columns, len(names)))
        self.sums[np.arange(statistic_columns), owners[:statistic_columns]] = 1.0
        self.projected = np.empty((n, self.factor.shape[-1]))
        self.squares = self.projected[:, :statistic_columns]
        self.candidates = self.projected[:, statistic_columns:].reshape(n, -1, d)
        self.raw = np.empty((n, len(names)))
        self.location, self.scale = (t.double().numpy() for t in detector.gumbel_.unbind(-1))
        self.width, self.state_shape = (f, c), (*self.batch, f, c)
        self._returned = self._returned_array = None  # the last state returned, while finite (torch, numpy)

    # ----------------------------------------------------------------------------------------- the step
    def _forward(self) -> None:
        """The members' outputs of the rows in ``x``, their mean at (s, a) and (s, 0) (in the ``blocks``' motion
        and effect rows) and the total predictive standard deviation [n, D] (``self.var``) at (s, a)."""
        np.dot(self.x, self.first, out=self.h0)
        _silu_of_double(self.h0, self.t0)
        for h, w, bias, y, t in self.layers:
            np.matmul(h, w, out=y)
            np.add(y, bias, out=y)
            if t is not None:
                _silu_of_double(y, t)
        scale = 1.0 / self.members
        np.multiply(np.add.reduce(self.mean_rows, 0, out=self.mixture), scale, out=self.mixture)
        dev = np.subtract(self.mean_a, self.m, out=self.dev)
        np.multiply(dev, dev, out=dev)
        if self.bounded:  # member variance e^lo + 1 / (e^-hi + e^-raw), in place of -raw
            neg_hi, e_lo, cap = self.var_terms
            v = self.member_var
            np.exp(np.minimum(v, cap, out=v), out=v)
            np.reciprocal(np.add(v, neg_hi, out=v), out=v)
            np.add(dev, np.add(v, e_lo, out=v), out=dev)
        var = np.multiply(np.add.reduce(dev, 0, out=self.var), scale, out=self.var)
        np.maximum(np.sqrt(var, out=var), _TINY, out=var)

    def _near(self) -> bool:
        """Whether s and a are finite and (a sufficient test) within :data:`MAX_INPUT_Z` training stds."""
        u = np.multiply(np.subtract(self.x_in, self.in_mean, out=self.input_z), self.in_scale, out=self.input_z)
        return np.vdot(u, u) <= 1.0  # NaN and inf fail it

    def _residual(self, nxt: np.ndarray) -> bool:
        """The model-whitened residual's numerator (s' − s) / σ_Δ − m; whether it and the spread are finite."""
        w = self.w
        np.subtract(np.multiply(np.subtract(nxt, self.x_obs, out=w), self.inv_std, out=w), self.m, out=w)
        return math.isfinite(np.vdot(w, self.var))  # the spread is >= _TINY: NaN or inf in either shows

    def _whiten(self) -> np.ndarray:
        """The per-step features [n, 3 + D] (float32, column 0 of the step buffer) from the blocks."""
        if self.action:  # the predicted action effect: the mean at (s, a) less the mean at (s, 0)
            np.subtract(self.m, self.effect, out=self.effect)
        np.divide(self.blocks, self.sd_column, out=self.blocks)
        np.subtract(self.w, self.mu, out=self.w)
        np.matmul(self.blocks, self.inv_l_t, out=self.whitened)  # [r, u_motion, u_effect]
        np.matmul(self.whitened, self.whitened_t, out=self.gram)
        norms = self.direction_norms
        np.maximum(np.sqrt(self.gram_diagonal, out=norms), _TINY, out=norms)
        np.subtract(np.divide(self.gram_r, self.norms, out=self.quotients), self.scalar_mean, out=self.z_scalars)
        self.z_r[...] = self.r
        return self.features

    def __call__(self, observation, action, next_observation, state=None):
        n = self.n
        self.x_states[...] = observation.numpy().reshape(n, -1)
        self.x_act[...] = action.detach().numpy().reshape(n, -1)
        nxt = next_observation.numpy().reshape(n, -1)
        if state is None:
            prev, finite = self.zeros, True
        elif state is self._returned:  # the finite state of the last step
            prev, finite = self._returned_array, True
        else:
            prev = state.numpy().reshape(n, *self.width)
            finite = math.isfinite(np.add.reduce(prev, None))
        if finite and self._near():
            self._forward()
            if self._residual(nxt) and math.isfinite(np.add.reduce(self._whiten(), None)):
                return self._finish(prev, None)
        with np.errstate(all="ignore"):  # inf - inf in the forward, 0 * inf in the EWMA of a latched state
            return self._checked(nxt, prev)

    def _checked(self, nxt: np.ndarray, prev: np.ndarray):
        """The step of any inputs and state, row by row as the batched path: +inf features where s or a is
        non-finite or too far out or the spread is not finite, latched rows where a feature or the state is not."""
        self._forward()
        self._residual(nxt)
        z, sd = self._whiten(), self.var
        far = np.abs(np.subtract(self.x_in, self.in_mean, out=self.input_z), out=self.input_z)
        z[~(np.multiply(far, self.in_scale, out=far) <= 1.0).all(-1) | ~np.isfinite(sd).all(-1)] = np.inf
        return self._finish(prev, ~np.isfinite(z).all(-1) | np.isinf(prev).reshape(self.n, -1).any(-1))

    def _finish(self, prev: np.ndarray, bad: np.ndarray | None):
        """The new state, its score and attribution; ``bad``: the rows that latch at +inf (None: no row)."""
        new = self._advance(prev)
        if bad is not None:
            new[bad] = np.inf
        stats = self._statistics(new)
        if bad is not None:
            stats[bad] = np.inf
        score = torch.from_numpy(np.maximum.reduce(stats, -1).astype(np.float32).reshape(self.batch))
        state = torch.from_numpy(new.reshape(self.state_shape))
        finite = bad is None or not bad.any()
        self._returned, self._returned_array = (state, new) if finite else (None, None)
        if self.attribution:
            self.detector._last_attribution[:] = state, self._attribute(stats, bad)
        return score, state

    def _advance(self, prev: np.ndarray) -> np.ndarray:
        """One EWMA step of the features in column 0 of the step buffer, as ``ResidualDetector._advance`` (same
        float32 operations, same order)."""
        steps = self.steps
        if self.clip is None:
            self.steps_smoothed[...] = self.features_column
        else:  # the smoothed statistics see bounded steps; column 0 the raw value
            np.minimum(np.maximum(self.features_column, -self.clip, out=self.steps_smoothed), self.clip,
                       out=self.steps_smoothed)
        np.multiply(steps, self.weights, out=steps)
        new = np.multiply(self.keep, prev)
        return np.add(new, steps, out=new)

    def _statistics(self, state: np.ndarray) -> np.ndarray:
        """Every statistic [n, S] in reduced Gumbel units, and (in ``self.candidates``) the squared per-dimension
        attribution of every candidate residual."""
        n = self.n
        projected = np.matmul(state.reshape(n, -1), self.factor, out=self.projected)
        np.multiply(projected, projected, out=projected)
        raw = np.log1p(np.matmul(self.squares, self.sums, out=self.raw), out=self.raw)
        return np.divide(np.subtract(raw, self.location, out=raw), self.scale, out=raw)

    def _attribute(self, stats: np.ndarray, bad: np.ndarray | None) -> torch.Tensor:
        """:meth:`ResidualDetector.state_attribution` of the state just advanced, from its statistics."""
        candidates = stats[:, self.candidate_stats]
        if bad is not None:
            candidates = np.nan_to_num(candidates, nan=0.0, posinf=0.0)
        per_dim = self.candidates[self.rows, candidates.argmax(-1)]
        if bad is not None:
            per_dim[bad | ~np.isfinite(per_dim).all(-1)] = 1.0
        total = np.add.reduce(per_dim, -1, keepdims=True)
        if np.minimum.reduce(total, None) > 0:
            shares = np.divide(per_dim, total, out=per_dim)
        else:
            shares = np.where(total > 0, per_dim / np.maximum(total, 1e-30), 1.0 / self.d)
        return torch.from_numpy(shares.astype(np.float32).reshape(*self.batch, self.d))

