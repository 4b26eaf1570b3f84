"""The compiled per-step kernels of the CPU step scorers (numba, ``cache=True``): one call scores one env step.

An env step scores one transition per sub-env, where a numpy call on a few dozen numbers costs more than its
arithmetic; here the whole step of PEDM's ``"numpy"`` scorer (:func:`pedm_step`) and of the ResidualDetector's
(:func:`residual_step`) is one compiled function over arrays prepared when the scorer is built
(:func:`ensemble_arrays`, :func:`variance_terms`). Products of operands of one dtype go to BLAS (``np.dot``, SciPy's
binding); float32 weights under float64 rows to loops that accumulate in float64 (half the weights' memory
traffic). Those loops read the weights row by row, one sequential stream: over the paper-size base's 15 hidden
products under two float64 rows (thread CPU time, 1 thread, the 2-core AMD EPYC otherwise idle, three runs) they
took 178–325 µs warm and 206–387 µs right after a 64 MB read. Variants 1.3 to 2.3 times as fast warm in the
same runs (each output a dot product over transposed weights, or two or four weight rows per pass) took 344–647 µs
cold, slower than these loops in every run; software prefetch did not change that, and through ``OODTransform``
in a rollout the transposed one added +0.710 and +1.342 ms per step where these loops added +0.703 and +1.393 (two
paired runs). With 8 sub-envs BLAS stays: every product of the paper-size models as these loops over float32
weights, through ``OODTransform`` on a ``SerialEnv`` of 8 HalfCheetah-v5 (two paired runs, the pair's order swapped,
the other core held idle), added +1.524 and +1.791 ms per step for PEDM where BLAS added +1.476 and +1.825, and for
the ResidualDetector +3.259 and +3.281 ms where its float64 BLAS added +2.992 and +3.210: no faster. The SiLU runs
on :func:`silu` / :func:`silu32`, whose exponential vectorises (numba's ``math.exp`` is a scalar libm call, eight
times slower than numpy's on a layer of 1000 units); everything else is loops over the sub-envs. The EWMA state is
float32 and rounds as the batched path's ``keep * state + weights * z`` (no floating-point contraction there).

This module imports numba; the step scorers import it when they are built, ``import torchrl_ood`` does not. The
first build on a machine compiles the kernels and caches them beside this file (or in numba's user cache where
that is not writable); later processes load them. Measured on the 2-core machine shared at load 2.8: the first
ResidualDetector scorer of a machine 18 s (a sub-env batch, another signature, 6 s more; PEDM's 8 s), from the
cache 0.8 s for the first scorer of a process (numba's import and SciPy's BLAS binding included), 0.03 s for the
next ones.

Example:
    >>> import numpy as np
    >>> from torchrl_ood.detectors.step_kernels import silu
    >>> y = np.array([-1.0, 0.0, 2.0]); silu(y, np.empty(3, np.int64), np.empty(3))
    >>> np.allclose(y, [-1 / (1 + np.e), 0.0, 2 / (1 + np.exp(-2.0))], rtol=1e-15)
    True
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.extending import overload

from torchrl_ood.detectors.residual_step import _R, _TINY

__all__ = ["ensemble_arrays", "pedm_step", "residual_step", "silu", "silu32", "variance_terms"]

_LOG2E, _LN2_HI, _LN2_LO = 1.4426950408889634, 6.93147180369123816490e-01, 1.90821492927058770002e-10
_EXP_CAP = 40.0  # -raw is capped at 40 - lo: beyond it 1 / e^-raw is below float64 rounding of e^lo
_TAYLOR = tuple(1.0 / math.factorial(k) for k in range(13, -1, -1))  # exp on |r| <= ln(2) / 2: error < 1e-17
# the same in float32 (16 lanes, not 8): degree 7 (error < 6e-9, below float32's rounding), -y within [-87, 87]
_TAYLOR32 = tuple(np.float32(1.0 / math.factorial(k)) for k in range(7, -1, -1))
_LOG2E32, _LN2_HI32, _LN2_LO32 = np.float32(_LOG2E), np.float32(0.693145751953125), np.float32(1.428606765330187e-06)


def ensemble_arrays(params, rows: int, dtype, weight_dtype=None) -> tuple:
    """The operands of :func:`_forward` for ``rows`` rows from the layers ``params`` ((weight [M, in, out], bias
    [M, 1, out]) tensors, the first to the head): first [in + 1, M·H] (its bias the last row), hidden [L, M, H, H],
    their biases [L, M, H], head [M, H, out], its bias [M, out], every hidden layer zero-padded to the widest (a
    padded unit is silu(0) = 0, with zero weights out); then the work buffers (h0, hs, out, bits, poly). The
    weights in ``weight_dtype`` (default ``dtype``; float32 under float64 rows: :func:`_product`), the rest in
    ``dtype``."""
    params = [(w.detach().cpu().numpy(), b.detach().cpu().numpy()[:, 0]) for w, b in params]
    (weight, bias), hidden, (head, head_bias) = params[0], params[1:-1], params[-1]
    members, width = weight.shape[0], max(w.shape[-1] for w, _ in params[:-1])
    weight_dtype = dtype if weight_dtype is None else weight_dtype

    def padded(a, *shape, dtype=weight_dtype):
        out = np.zeros(shape, dtype)
        out[tuple(slice(0, n) for n in a.shape)] = a
        return out

    first = padded(np.concatenate([weight, bias[:, None]], 1), members, weight.shape[1] + 1, width)
    first = np.ascontiguousarray(first.transpose(1, 0, 2).reshape(-1, members * width))
    hidden_w = np.zeros((len(hidden), members, width, width), weight_dtype)
    hidden_b = np.zeros((len(hidden), members, width), dtype)
    for layer, (w, b) in enumerate(hidden):
        hidden_w[layer], hidden_b[layer] = padded(w, members, width, width), padded(b, members, width, dtype=dtype)
    units, out = rows * members * width, head.shape[-1]
    return (first, hidden_w, hidden_b, padded(head, members, width, out), head_bias.astype(dtype),
            np.empty((rows, members * width), dtype), np.empty((len(hidden) + 1, members, rows, width), dtype),
            np.empty((members, rows, out), dtype), np.empty(units, np.int32 if dtype == np.float32 else np.int64),
            np.empty(units, dtype))


def variance_terms(bounds, members: int, out_dim: int) -> np.ndarray:
    """The log-variance bound (max_logvar, min_logvar) [M, 1, D] each, or None, as [3, M, D] float64: e^-hi, e^lo
    and the cap of -raw, for the closed form exp(lo + softplus(hi - softplus(hi - raw) - lo)) = e^lo + 1 / (e^-hi
    + e^-raw) of :func:`_features` and :func:`_particle_score`; NaN for deterministic members (no variance)."""
    terms = np.full((3, members, out_dim), np.nan)
    if bounds is not None:
        hi, lo = (t.detach().double().cpu().numpy()[:, 0] for t in bounds)
        terms[:] = np.exp(-hi), np.exp(lo), np.minimum(_EXP_CAP - lo, 700.0)
    return terms


@njit(cache=True)
def silu(y, bits, poly):
    """y <- y / (1 + e^-y), in place on a contiguous float64 array; ``bits`` (int64) and ``poly`` (float64), of
    its size, are work buffers. e^-y = 2^k e^r (k = round(-y / ln 2), a degree-13 Taylor polynomial of e^r, 2^k
    written as the bits of a float64), in two loops that vectorise; -y is clamped to [-700, 700] (silu(-700) is
    -700 e^-700, below every rounding of the layer's other units)."""
    flat, scale = y.reshape(-1), bits.view(np.float64)
    for i in range(flat.size):
        v = min(max(-flat[i], -700.0), 700.0)
        k = math.floor(v * _LOG2E + 0.5)
        r = (v - k * _LN2_HI) - k * _LN2_LO
        q = _TAYLOR[0]
        for c in _TAYLOR[1:]:
            q = q * r + c
        poly[i] = q
        bits[i] = (np.int64(k) + 1023) << 52
    for i in range(flat.size):
        flat[i] = flat[i] / (1.0 + poly[i] * scale[i])


@njit(cache=True)
def silu32(y, bits, poly):
    """:func:`silu` for a contiguous float32 array, in float32 (``bits`` int32, ``poly`` float32): -y clamped to
    [-87, 87], where e^-y stays finite."""
    flat, scale = y.reshape(-1), bits.view(np.float32)
    for i in range(flat.size):
        v = min(max(-flat[i], np.float32(-87.0)), np.float32(87.0))
        k = np.floor(v * _LOG2E32 + np.float32(0.5))
        r = (v - k * _LN2_HI32) - k * _LN2_LO32
        q = _TAYLOR32[0]
        for c in _TAYLOR32[1:]:
            q = q * r + c
        poly[i] = q
        bits[i] = (np.int32(k) + np.int32(127)) << np.int32(23)
    for i in range(flat.size):
        flat[i] = flat[i] / (np.float32(1.0) + poly[i] * scale[i])


def _activate(y, bits, poly):
    """SiLU in place inside the kernels: :func:`silu32` on float32, :func:`silu` on float64."""


@overload(_activate)
def _activate_kernel(y, bits, poly):
    if y.dtype == types.float32:
        return lambda y, bits, poly: silu32(y, bits, poly)
    return lambda y, bits, poly: silu(y, bits, poly)


@njit(cache=True, fastmath={"contract"})
def _product(x, w, out):
    """out = x @ w for float64 rows ``x`` [R, K] and float32 weights ``w`` [K, N], accumulated in float64, two
    rows at a time (each weight read once per pair); the inner loop over the columns vectorises."""
    rows, inner = x.shape
    out[:] = 0.0
    for r in range(0, rows, 2):
        pair = r + 1 < rows
        for k in range(inner):
            a, b = x[r, k], x[r + 1, k] if pair else 0.0
            for j in range(w.shape[1]):
                out[r, j] += a * w[k, j]
                if pair:
                    out[r + 1, j] += b * w[k, j]


def _dot(x, w, out):
    """out = x @ w inside the kernels (see the overload below)."""


@overload(_dot)
def _dot_kernel(x, w, out):
    """BLAS (``np.dot``) when ``x`` and ``w`` share their dtype, else :func:`_product`."""
    if x.dtype == w.dtype:
        return lambda x, w, out: np.dot(x, w, out)
    return lambda x, w, out: _product(x, w, out)


@njit(cache=True)
def _forward(x, first, hidden, hidden_bias, head, head_bias, h0, hs, out, bits, poly):
    """The members' outputs ``out`` [M, R, 2D] of the rows ``x`` [R, in + 1] (last column 1: ``first``'s last row
    is the first layer's bias); ``hidden`` [L, M, H, H], ``head`` [M, H, 2D]; ``h0``, ``hs`` are work buffers."""
    _dot(x, first, h0)
    _activate(h0, bits[:h0.size], poly[:h0.size])
    members, width = head.shape[0], head.shape[1]
    for m in range(members):
        hs[0, m] = h0[:, m * width:(m + 1) * width]
    for layer in range(hidden.shape[0]):
        for m in range(members):
            _dot(hs[layer, m], hidden[layer, m], hs[layer + 1, m])
            hs[layer + 1, m] += hidden_bias[layer, m]
        _activate(hs[layer + 1], bits[:hs[layer + 1].size], poly[:hs[layer + 1].size])
    for m in range(members):
        _dot(hs[hidden.shape[0], m], head[m], out[m])
        out[m] += head_bias[m]


@njit(cache=True)
def _load(observation, action, x, input_mean, input_scale, bad):
    """The rows (s, a, 1) and, below them when ``x`` has twice as many rows, (s, 0, 1); ``bad[i]`` where s or a is
    not finite or farther than ``1 / input_scale`` from ``input_mean``; such a row is loaded as zeros (the forward
    stays finite; its result is not used)."""
    n, d = observation.shape
    for i in range(n):
        bad[i] = False
        for j in range(input_mean.size):
            v = observation[i, j] if j < d else action[i, j - d]
            bad[i] = bad[i] or not abs((v - input_mean[j]) * input_scale[j]) <= 1.0  # NaN fails it too
        for j in range(input_mean.size):
            v = 0.0 if bad[i] else (observation[i, j] if j < d else action[i, j - d])
            x[i, j] = v
            if x.shape[0] > n and j < d:
                x[n + i, j] = v


@njit(cache=True)
def _features(nxt, x, out, bad, bounds, inv_std, mu, inv_l_t, scalar_mean, z):
    """The per-step features ``z`` [n, 3 + D] (float32; +inf on a row the model cannot judge) from the members'
    outputs: the whitened residual, its projections on the predicted motion and action effect (see
    :mod:`~torchrl_ood.detectors.residual`), as ``ResidualDetector._whiten``. ``bounds`` [3, M, D]: e^-hi, e^lo
    and the cap of -raw of the closed-form log-variance bound (rows of NaN: deterministic members)."""
    members, n, d = out.shape[0], nxt.shape[0], nxt.shape[1]
    blocks, white = np.empty((3, d)), np.empty((3, d))
    for i in range(n):
        for j in range(d):
            m, m0, var = 0.0, 0.0, 0.0
            for k in range(members):
                m += out[k, i, j]
                m0 += out[k, n + i, j] if out.shape[1] > n else 0.0
                if bounds[0, k, j] == bounds[0, k, j]:  # e^lo + 1 / (e^-hi + e^-raw)
                    var += bounds[1, k, j] + 1.0 / (bounds[0, k, j] + math.exp(min(-out[k, i, d + j],
                                                                                    bounds[2, k, j])))
            m, m0 = m / members, m0 / members
            for k in range(members):
                var += (out[k, i, j] - m) ** 2
            sd = max(math.sqrt(var / members), _TINY)
            blocks[0, j] = ((nxt[i, j] - x[i, j]) * inv_std[j] - m) / sd - mu[j]
            blocks[1, j] = m / sd
            blocks[2, j] = (m - m0) / sd if out.shape[1] > n else 0.0
        white[:] = 0.0
        for a in range(3):  # [r, u_motion, u_effect] = blocks L^-T (the inner loop over columns vectorises)
            for k in range(d):
                for j in range(d):
                    white[a, j] += blocks[a, k] * inv_l_t[k, j]
        r2, ru1, ru2, u1, u2 = 0.0, 0.0, 0.0, 0.0, 0.0
        for j in range(d):
            r2 += white[0, j] * white[0, j]
            ru1 += white[0, j] * white[1, j]
            ru2 += white[0, j] * white[2, j]
            u1 += white[1, j] * white[1, j]
            u2 += white[2, j] * white[2, j]
        z[i, 0] = r2 / d - scalar_mean[0]
        z[i, 1] = ru1 / max(math.sqrt(u1), _TINY) - scalar_mean[1]
        z[i, 2] = ru2 / max(math.sqrt(u2), _TINY) - scalar_mean[2]
        for j in range(d):
            z[i, _R + j] = white[0, j]
        finite = not bad[i]
        for j in range(z.shape[1]):
            finite = finite and math.isfinite(z[i, j])
        if not finite:
            z[i, :] = np.inf


@njit(cache=True)
def _advance(prev, z, weights, keep, clip, state):
    """One EWMA step of the float32 state, as ``ResidualDetector._advance`` (the same float32 operations in the
    same order); a row with a non-finite feature or an infinite entry in ``prev`` latches at +inf. Returns the
    latched rows."""
    n, features, columns = state.shape
    latched = np.zeros(n, np.bool_)
    for i in range(n):
        bad = False
        for f in range(features):
            bad = bad or not math.isfinite(z[i, f])
            for c in range(columns):
                bad = bad or math.isinf(prev[i, f, c])
        latched[i] = bad
        for f in range(features):
            for c in range(columns):
                step = z[i, f] if c == 0 else min(max(z[i, f], -clip), clip)  # float32, as clip
                if bad:
                    state[i, f, c] = np.inf
                else:
                    state[i, f, c] = keep[c] * prev[i, f, c] + weights[c] * step
    return latched


@njit(cache=True)
def _statistics(state, latched, at, inv_scale, roots, gumbel, score, stats, work):
    """Every statistic [n, S] in reduced Gumbel units (``gumbel`` [2, S]: location, scale) and the score, their
    maximum (NaN if one is NaN); +inf on a latched row. ``at`` [5, A]: each statistic's index in
    ``stats`` (-1: not computed): row 0 column 0 ``"step"`` (|r|² / D), rows 1 to 3 the magnitude, motion and
    action EWMAs ((E / spread)², ``inv_scale`` [3, A]), row 4 the MEWMAs (|C^T E|² / D, ``roots`` [A, D, D] the
    factors C / sqrt(D) of S^-1); ``work`` [D] a buffer."""
    n, d, smoothed = state.shape[0], state.shape[1] - _R, state.shape[2] - 1
    for i in range(n):
        if at[0, 0] >= 0:
            total = 0.0
            for j in range(d):
                total += float(state[i, _R + j, 0]) ** 2
            stats[i, at[0, 0]] = total / d
        for q in range(_R):
            for k in range(smoothed):
                if at[1 + q, k] >= 0:
                    stats[i, at[1 + q, k]] = (state[i, q, 1 + k] * inv_scale[q, k]) ** 2
        for k in range(smoothed):
            if at[4, k] >= 0:
                work[:] = 0.0
                for m in range(d):  # the inner loop over the columns vectorises
                    for j in range(d):
                        work[j] += state[i, _R + m, 1 + k] * roots[k, m, j]
                stats[i, at[4, k]] = np.sum(work * work)
        best = -np.inf
        for s in range(stats.shape[1]):
            v = np.inf if latched[i] else (math.log1p(stats[i, s]) - gumbel[0, s]) / gumbel[1, s]
            stats[i, s] = v
            if v != v or v > best:  # once NaN, no value compares greater
                best = v
        score[i] = best


@njit(cache=True)
def _attribute(state, stats, latched, candidates, per_dim, shares):
    """Each dimension's share [n, D] of the candidate residual (``candidates`` [2, K]: its state column, its
    statistic) whose statistic is largest, as L E per dimension over its nominal spread (``per_dim`` [D, D]),
    squared, as ``ResidualDetector.state_attribution``: equal shares on a latched row or a zero total."""
    n, d = shares.shape
    for i in range(n):
        best, value = 0, -np.inf
        for c in range(candidates.shape[1]):
            v = stats[i, candidates[1, c]]
            v = 0.0 if (v != v or v == np.inf) else v
            if v > value:
                best, value = c, v
        shares[i, :] = 0.0
        for m in range(d):
            for j in range(d):
                shares[i, j] += state[i, _R + m, candidates[0, best]] * per_dim[m, j]
        total, finite = 0.0, not latched[i]
        for j in range(d):
            shares[i, j] = shares[i, j] * shares[i, j]
            finite = finite and math.isfinite(shares[i, j])
        for j in range(d):
            shares[i, j] = shares[i, j] if finite else 1.0
            total += shares[i, j]
        for j in range(d):
            shares[i, j] = shares[i, j] / max(total, 1e-30) if total > 0 else 1.0 / d


@njit(cache=True)
def residual_step(observation, action, nxt, prev, c, state, score, shares):
    """One step of :class:`~torchrl_ood.detectors.residual_step.NumpyResidualStep`: ``c`` is its tuple of
    prepared arrays and buffers; writes the new ``state`` [n, F, 1 + A], ``score`` [n] and attribution ``shares``
    [n, D] (when ``c``'s candidate list is not empty)."""
    (x, first, hidden, hidden_bias, head, head_bias, h0, hs, out, bits, poly, input_mean, input_scale, bad, bounds,
     inv_std, mu, inv_l_t, scalar_mean, z, weights, keep, clip, at, inv_scale, roots, gumbel, stats, work,
     candidates, per_dim) = c
    _load(observation, action, x, input_mean, input_scale, bad)
    _forward(x, first, hidden, hidden_bias, head, head_bias, h0, hs, out, bits, poly)
    _features(nxt, x, out, bad, bounds, inv_std, mu, inv_l_t, scalar_mean, z)
    latched = _advance(prev, z, weights, keep, clip, state)
    _statistics(state, latched, at, inv_scale, roots, gumbel, score, stats, work)
    if candidates.shape[1]:
        _attribute(state, stats, latched, candidates, per_dim, shares)


@njit(cache=True)
def _particle_score(out, target, bounds, bank, terms, squares, errors, how, score):
    """PEDM's score [n] from the members' outputs ``out`` [M, n, 2D] and the standardised ``target`` [n, D]:
    ``how`` 0, 1, 2 the min, mean or max over members and particles of the particles' mean squared error
    (|r|² + [v, r·sqrt(v)] · bank) / D clipped at 0 (``bank`` [M, 2D, K]: :func:`~torchrl_ood.scores.particle_bank`),
    NaN if one is NaN; 3 the predictive variance. ``bounds`` as in :func:`_features`."""
    members, n, d = out.shape[0], target.shape[0], target.shape[1]
    particles = bank.shape[-1]
    score[:] = np.inf if how == 0 else (-np.inf if how == 2 else 0.0)
    for m in range(members):
        for i in range(n):
            squares[i] = 0.0
            for j in range(d):
                v = 0.0
                if bounds[0, m, j] == bounds[0, m, j]:  # e^lo + 1 / (e^-hi + e^-raw)
                    v = bounds[1, m, j] + 1.0 / (bounds[0, m, j] + math.exp(min(-out[m, i, d + j], bounds[2, m, j])))
                r = target[i, j] - out[m, i, j]
                terms[i, j], terms[i, d + j] = v, r * math.sqrt(v)
                squares[i] += r * r
        if how == 3:
            for i in range(n):
                for j in range(d):
                    score[i] += terms[i, j] / members
            continue
        np.dot(terms, bank[m], errors)
        for i in range(n):
            for k in range(particles):
                e = (squares[i] + errors[i, k]) / d
                if e < 0.0:  # rounding: errors are >= 0 by definition
                    e = 0.0
                if how == 1 or e != e:
                    score[i] = score[i] + e
                elif (e < score[i]) if how == 0 else (e > score[i]):  # NaN, once there, stays
                    score[i] = e
    for i in range(n):
        if how == 1:
            score[i] /= members * particles
        elif how == 3:  # the members' mean variance + their disagreement, averaged over the dims
            total = score[i]
            for j in range(d):
                mean, spread = 0.0, 0.0
                for m in range(members):
                    mean += out[m, i, j]
                mean /= members
                for m in range(members):
                    spread += (out[m, i, j] - mean) ** 2
                total += spread / members
            score[i] = total / d


@njit(cache=True)
def pedm_step(observation, action, nxt, c, score):
    """One step of PEDM's ``"numpy"`` scorer (:func:`~torchrl_ood.detectors.pedm_step.numpy_step_scorer`): ``c``
    its prepared arrays; writes ``score`` [n], +inf where s, a or s' is not finite (as ``score_step``)."""
    (x, first, hidden, hidden_bias, head, head_bias, h0, hs, out, bits, poly, bounds, inv_std, bank, terms, squares,
     errors, target, bad, how) = c
    n, d = observation.shape
    for i in range(n):
        finite = True
        for j in range(x.shape[1] - 1):
            v = observation[i, j] if j < d else action[i, j - d]
            finite = finite and math.isfinite(v)
            x[i, j] = v
        for j in range(d):
            target[i, j] = (nxt[i, j] - observation[i, j]) * inv_std[j]
            finite = finite and math.isfinite(target[i, j])
        bad[i] = not finite
        if bad[i]:
            x[i, :-1] = 0.0
    _forward(x, first, hidden, hidden_bias, head, head_bias, h0, hs, out, bits, poly)
    _particle_score(out, target, bounds, bank, terms, squares, errors, how, score)
    for i in range(n):
        if bad[i]:
            score[i] = np.inf
