"""Residual monitor: a few statistics of the *signed, empirically whitened* prediction residual of a PEDM ensemble,
each on the scale of its own nominal episode maxima, accumulated over the episode.

PEDM's score measures how *large* the prediction error is. A fault that makes the system calmer (a weaker
actuator, a heavier body) lowers that error with the motion, and the score falls. The residual vector carries
more: under such a fault the realised motion is systematically *smaller than predicted along the predicted
motion*; under an offset it is biased in a fixed direction. Per step, from the ensemble's mixture mean m(s, a)
and total predictive variance v (mean member variance + member disagreement), in PEDM's normalised units:

1. w = (s' - s - m) / sqrt(v), then **whitened with the empirical nominal statistics**: r = L^-1 (w - mu), with
   mu and L L^T = Sigma the mean and (shrunk) covariance of w on standardisation episodes. The model's own
   variance is not calibrated on nominal data (the spread of nominal w is not 1, and its dimensions correlate);
   r is, on those episodes, zero-mean with identity covariance.
2. Two signed projections of r, on the whitened predicted **motion** (m + mean delta) / sqrt(v) and on the
   whitened predicted **action effect** (m(s, a) - m(s, 0)) / sqrt(v) (one more batched forward pass): a weaker or
   stronger actuator scales exactly the second; a calmer or livelier system the first.

The statistics (``statistics``, a subset of :data:`STATISTICS`), for every EWMA weight lambda of ``smoothing``
(E_t = (1 - lambda) E_{t-1} + lambda x_t, E_0 = 0, each x_t clipped to [-clip, clip] so that a rare large nominal
residual cannot set a slow statistic's level):

- ``"step"``: |r_t|^2 / D, the per-step chi^2 — abrupt faults, a push, a sensor jump;
- ``"magnitude"``: the EWMA of |r_t|^2 / D less its nominal mean, squared over its nominal spread — a sustained rise of the
  error (a slippery floor, noise) or fall (a calmer system), two-sided;
- ``"motion"``, ``"action"``: the EWMA of each projection less its nominal mean (a model biased along the
  direction has one, which a fault can remove), squared over its nominal spread (the EWMA's long-run
  spread, autocorrelation included, measured on the standardisation episodes) — two-sided, so a weaker and a
  stronger actuator alike;
- ``"mewma"``: the multivariate EWMA of r, E^T S^-1 E / D with S the empirical covariance of E on the
  standardisation episodes (Hotelling's T^2 of a MEWMA chart) — persistent biases, sensor offsets and stuck
  values on any dimension.

**One false-alarm budget for all of them.** Each statistic is put on the scale of its own nominal *episode
maxima*: a Gumbel law (the law of a maximum) fitted by its moments to the per-episode maxima of log(1 + x) on the
standardisation episodes, cross-fitted (each half's maxima under the standardisation estimated on the other half:
in-sample maxima of the slow MEWMA are too small, see docs/design.md). The logarithm, because nominal residuals
are heavy-tailed: the maximum of a heavy-tailed statistic is Gumbel on a log scale, and the moments — which the
largest maxima drive — give a statistic whose nominal maxima spread widely a wide law, not a narrow one that an
unlucky episode would exceed by many units. Each statistic is reported in its law's reduced units
(log(1 + x) - location) / scale, so a nominal episode's maximum has about the same law for every statistic and
the maximum over the K statistics spends about 1/K of the budget on each, whatever their tails; the final
threshold on that maximum is the conformal order statistic of *other* nominal episodes' maxima
(:class:`~torchrl_ood.detectors.episode_calibration.EpisodeCalibration`), which makes the per-episode false-alarm
rate exact whatever the dependence between the statistics. Few statistics, because each one added raises the
threshold of all the others (the alarm issue measured a max over dozens of statistics lose a calm fault's signal).

The reasons and the measurements that chose this set are in docs/design.md ("The residual monitor").

Attribution (:meth:`ResidualDetector.attribute`, and ``OODTransform`` online as ``("next", "ood_attribution")``):
each state dimension's share (summing to 1) of the residual at the time scale whose ``"step"`` / ``"mewma"``
statistic is largest, mapped back from r to w (L E) and standardised per dimension: the dimensions of the state
*change* that the model mispredicts, not the input that caused it. A sensor fault on s_k shows at s_k at its
onset (the reported s_k jumps), then at the dimensions whose predicted motion depends on s_k.

Online use in ``OODTransform`` keeps one EWMA state [features, time scales] per sub-env, reset with the episode
(partial resets included); offline ``score(td)`` runs each episode in time order and equals the online values
within ``SCORE_TOLERANCE`` (the residuals are computed in float64, see ``_ensemble64``).

Safety: a step the model cannot judge scores ``+inf`` (flagged), and every statistic of its episode then stays
``+inf`` (latched) until the episode is reset. Unjudgeable: NaN/Inf in s, a or s'; an s or a more than
:data:`MAX_INPUT_Z` training standard deviations out (the members' disagreement grows with such an input and would
whiten the residual back to a nominal size); a predicted mean or variance that is not finite.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood import PEDM, ResidualDetector
    >>> def episodes(n, seed, gain=1.0):
    ...     g = torch.Generator().manual_seed(seed)
    ...     obs, act = torch.randn(n, 60, 2, generator=g), torch.randn(n, 60, 1, generator=g)
    ...     nxt = obs + gain * act + 0.05 * torch.randn(n, 60, 2, generator=g)
    ...     return TensorDict({"observation": obs, "action": act, "next": {"observation": nxt}}, [n, 60])
    >>> pedm = PEDM.fit(episodes(8, 0), hidden=(32,), max_epochs=200, progress=False)
    >>> monitor = ResidualDetector(pedm).fit(episodes(10, 1)).calibrate(episodes(20, 2), target=0.05)
    >>> len(monitor.statistic_names), monitor.statistic_names[:3]
    (9, ['step', 'magnitude@0.2', 'magnitude@0.03'])
    >>> bool(monitor.predict(episodes(4, 3, gain=0.5)).any(-1).all())  # the actuator lost half its gain
    True
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import torch
from tensordict import TensorDictBase

from torchrl_ood.data import Transitions, episode_steps, read_transitions
from torchrl_ood.detectors.base import NotFittedError, OODDetector, sub_env_index
from torchrl_ood.detectors.ensemble import gaussian_output
from torchrl_ood.detectors.episode_calibration import EpisodeCalibration
from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.detectors.residual_step import _R, _SCALARS, _TINY, MAX_INPUT_Z, numpy_residual_scorer
from torchrl_ood.detectors.wrapped import BaseWrapper, base_spec, resolve_base

STATISTICS = ("step", "magnitude", "motion", "action", "mewma")
SMOOTHING = (0.2, 0.03)
_CHUNK = 8192
#: Covariance shrinkage towards its diagonal (and a floor of this share of the mean variance): a state dimension
#: that never moves in nominal data (a constant sensor) has zero residual variance, which no inverse survives.
SHRINKAGE = 1e-3
_EULER = 0.5772156649015329  # the mean of a standard Gumbel law


class ResidualDetector(BaseWrapper, EpisodeCalibration, OODDetector):
    """Statistics of the empirically whitened signed residual of a fitted PEDM, one budget (see the module docstring).

    Args:
        base: the fitted :class:`PEDM` whose ensemble predicts (its mean and variance only: no particles). The
            dict form is what ``get_params`` returns and checkpoints store.
        statistics: any of ``"step"``, ``"magnitude"``, ``"motion"``, ``"action"``, ``"mewma"`` (in that order).
        smoothing: EWMA weights of the newest step for the smoothed statistics, each in (0, 1).
        clip: bound on the whitened per-step values that enter the smoothed statistics; None: none.

    Fitted attributes (from standardisation episodes, see :meth:`fit`): ``residual_mean_`` [D] and
    ``residual_cholesky_`` [D, D] (mu and L of w), ``scalar_mean_`` [3] and ``scalar_scale_`` [3, A] (nominal mean
    of the magnitude and the projections, spread of their EWMAs), ``mewma_precision_`` [A, D, D] (S^-1 per weight)
    and ``gumbel_`` [S, 2] (location and scale of each statistic's episode maxima), A weights, S statistics;
    ``threshold_`` after :meth:`calibrate`.

    Example:
        >>> from torchrl_ood import PEDM, ResidualDetector
        >>> ResidualDetector(PEDM(), statistics=("step", "action"), smoothing=(0.2, 0.05)).statistic_names
        ['step', 'action@0.2', 'action@0.05']
    """

    sequential = True

    def __init__(self, base: PEDM | dict, statistics: Sequence[str] = STATISTICS,
                 smoothing: Sequence[float] = SMOOTHING, clip: float | None = 3.0):
        base, pending_dims = resolve_base(base, PEDM, "a fitted PEDM (its ensemble predicts the residual)")
        super().__init__(base.observation_key, base.action_key, base.next_observation_key, base.score_key)
        smoothing = [float(a) for a in smoothing]
        if not all(0.0 < a < 1.0 for a in smoothing):
            raise ValueError(f"smoothing must be EWMA weights in (0, 1), got {smoothing}")
        unknown = [s for s in statistics if s not in STATISTICS]
        if unknown or not statistics:
            raise ValueError(f"unknown or no statistics {list(statistics)}; valid: {', '.join(STATISTICS)}")
        self.statistics = [s for s in STATISTICS if s in statistics]
        if not smoothing and self.statistics != ["step"]:
            raise ValueError(f"statistics {self.statistics} need at least one smoothing weight")
        if clip is not None and not clip > 0:
            raise ValueError(f"clip must be > 0 (or None), got {clip}")
        self.base = base
        self.smoothing = smoothing
        weights = torch.tensor([1.0, *smoothing])  # column 0: the per-step values themselves
        self._weights = weights, 1.0 - weights, weights < 1.0
        self.clip = None if clip is None else float(clip)
        self.residual_mean_: torch.Tensor | None = None
        self.residual_cholesky_: torch.Tensor | None = None
        self.scalar_mean_: torch.Tensor | None = None
        self.scalar_scale_: torch.Tensor | None = None
        self.mewma_precision_: torch.Tensor | None = None
        self.gumbel_: torch.Tensor | None = None
        self._pending_base_dims = pending_dims
        self._cache64 = None

    # ----------------------------------------------------------------------------------------- parameters
    def get_params(self) -> dict[str, Any]:
        """Constructor arguments, JSON-friendly: ``base`` is given as its spec (class, params, dims, threshold)."""
        return {"base": base_spec(self.base), "statistics": list(self.statistics), "smoothing": list(self.smoothing),
                "clip": self.clip}

    @property
    def statistic_names(self) -> list[str]:
        """The statistics in the order of ``gumbel_``: ``"step"``, then each smoothed one per weight."""
        names = ["step"] if "step" in self.statistics else []
        return names + [f"{s}@{a:g}" for s in self.statistics if s != "step" for a in self.smoothing]

    @property
    def supports_attribution(self) -> bool:
        return "step" in self.statistics or "mewma" in self.statistics

    def _require_fitted(self):
        super()._require_fitted()
        if self.gumbel_ is None:
            raise NotFittedError("this ResidualDetector is not fitted yet: call fit(nominal transitions) first")

    # ----------------------------------------------------------------------------------------- residuals
    def _ensemble64(self):
        """The base ensemble's layers in float64 (first layer with its input z-scoring folded in) and its
        log-variance bounds: cached, rebuilt when a source tensor changes.

        The residuals run in float64 because they cancel: the action effect m(s, a) - m(s, 0) and the projections
        divide differences of nearly equal predictions by their norm. In float32 the rounding of one kernel order
        (a rollout's single-row products online, its batched product offline) was amplified up to 3.7e-4 at a
        score of 2.93 under a noisy policy, ten times ``SCORE_TOLERANCE``; in float64 it stays at float32's
        own rounding of the result.
        """
        b = self.base
        (weight, bias), _ = b.inference_tensors()
        layers, net = b.net.layers[1:], b.net
        sources = (weight, bias, *(t for layer in layers for t in (layer.weight, layer.bias)), net.max_logvar,
                   net.min_logvar)
        key = tuple((t.data_ptr(), t._version) for t in sources)
        if self._cache64 is None or self._cache64[0] != key:
            with torch.no_grad():
                params = [(weight.double(), bias.double())]
                params += [(layer.weight.detach().double(), layer.bias.detach().double()) for layer in layers]
                bounds = (net.max_logvar.detach().double(), net.min_logvar.detach().double()) \
                    if b.probabilistic else None
            self._cache64 = key, (params, bounds)
        return self._cache64[1]

    def _residuals(self, data: Transitions, ensemble=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Model-whitened residuals w [N, D] and the directions [N, 2, D] (predicted motion, predicted action
        effect; zeros when no projection statistic needs it) in the same units, float64; rows the model cannot
        judge are +inf (see the module docstring)."""
        b, n = self.base, len(data)
        params, bounds = self._ensemble64() if ensemble is None else ensemble
        x = torch.cat([data.observation, data.action], -1).double()
        if "action" in self.statistics:  # the same states with zero action, in the same batched forward pass
            x = torch.cat([x, torch.cat([data.observation.double(), torch.zeros_like(data.action, dtype=x.dtype)],
                                        -1)])
        mean, logvar = gaussian_output(x.unsqueeze(0).expand(b.members, -1, -1), params, bounds, b.observation_dim_,
                                       inplace=True)
        m = mean[:, :n].mean(0)
        sd = (logvar[:, :n].exp().mean(0) + mean[:, :n].var(0, unbiased=False)).sqrt().clamp_min(_TINY)
        w = (b._targets(data).double() - m) / sd
        motion = (m + (b.delta_mean / b.delta_std).double()) / sd
        effect = (m - mean[:, n:].mean(0)) / sd if "action" in self.statistics else torch.zeros_like(w)
        directions = torch.stack([motion, effect], -2)
        far = ((torch.cat([data.observation, data.action], -1) - b.input_mean) / b.input_std).abs() > MAX_INPUT_Z
        ok = (torch.isfinite(torch.cat([w, m, sd], -1)).all(-1) & ~far.any(-1)).unsqueeze(-1)
        return torch.where(ok, w, math.inf), torch.where(ok.unsqueeze(-1), directions, 0.0)

    def _whiten(self, w: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Per-step features [N, 3 + D] (float32): |r|^2 / D and the projections of r = L^-1 (w - mu) on the
        whitened directions, each less its nominal mean (once fitted), then r itself; +inf rows stay +inf."""
        chol = self.residual_cholesky_.to(w)
        bad = ~torch.isfinite(w).all(-1, keepdim=True)
        r = torch.linalg.solve_triangular(chol, (torch.where(bad, 0.0, w) - self.residual_mean_.to(w)).T,
                                          upper=False).T
        u = torch.linalg.solve_triangular(chol, directions.reshape(-1, w.shape[-1]).T, upper=False).T
        u = u.reshape(directions.shape)
        projections = (r.unsqueeze(-2) * u).sum(-1) / u.norm(dim=-1).clamp_min(_TINY)
        scalars = torch.cat([r.square().mean(-1, keepdim=True), projections], -1)
        if self.scalar_mean_ is not None:
            scalars = scalars - self.scalar_mean_.to(scalars)
        return torch.where(bad, math.inf, torch.cat([scalars, r], -1)).float()

    def _features(self, data: Transitions) -> torch.Tensor:
        """Per-step features [N, 3 + D] (float32) of any transitions; +inf where s, a or s' is non-finite."""
        data, finite = self._finite_inputs(data)
        with torch.no_grad():
            parts = [self._whiten(*self._residuals(data.select(slice(i, i + _CHUNK))))
                     for i in range(0, len(data), _CHUNK)]
        z = torch.cat(parts) if parts else torch.empty(0, _R + self.observation_dim_)
        z = z.cpu().nan_to_num(nan=math.inf, posinf=math.inf, neginf=math.inf)
        if finite is not None:
            z = torch.where(finite.cpu().unsqueeze(-1), z, math.inf)
        return z

    # ----------------------------------------------------------------------------------------- statistics
    def init_state(self, batch_shape: torch.Size) -> torch.Tensor:
        """EWMA state [*batch, 3 + D, 1 + A] of ``batch_shape`` new episodes (zeros: the nominal mean); column 0
        holds the newest step's values, the others one EWMA per ``smoothing`` weight."""
        return torch.zeros(*batch_shape, _R + self.observation_dim_, 1 + len(self.smoothing))

    def reset_state(self, state: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        if mask is None:
            return torch.zeros_like(state)
        return state.masked_fill(mask.reshape(state.shape[:-2]).cpu()[..., None, None], 0.0)

    def _advance(self, state: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """One EWMA step: ``state`` [*b, F, 1 + A], ``z`` [*b, F] -> new state. A step with any non-finite feature
        sets every statistic of its sub-env to +inf, which stays (latched) until the episode is reset."""
        weights, keep, smoothed = self._weights
        bad = ~torch.isfinite(z).all(-1) | torch.isinf(state).flatten(-2).any(-1)
        z = z.unsqueeze(-1).expand(*z.shape, len(weights))
        if self.clip is not None:  # the smoothed statistics see bounded steps; column 0 the raw value
            z = torch.where(smoothed, z.clamp(-self.clip, self.clip), z)
        state = keep * state + weights * z
        return torch.where(bad[..., None, None], math.inf, state)

    def _raw_statistics(self, state: torch.Tensor) -> torch.Tensor:
        """The statistics [*b, S] in ``statistic_names`` order, before the Gumbel scaling."""
        d = self.observation_dim_
        r = state[..., _R:, :]
        out = []
        if "step" in self.statistics:
            out.append(r[..., 0].square().mean(-1, keepdim=True))
        for i, name in enumerate(_SCALARS):
            if name in self.statistics:
                out.append((state[..., i, 1:] / self.scalar_scale_[i]).square())
        if "mewma" in self.statistics:
            e = r[..., 1:]  # [*b, D, A]: one matrix product per weight (a GEMM over the batch, not a matvec a row)
            quad = torch.stack([((e[..., a] @ p) * e[..., a]).sum(-1) for a, p in enumerate(self.mewma_precision_)],
                               -1)
            out.append(quad.clamp_min(0.0) / d)
        return torch.cat(out, -1).log1p()

    def _statistics(self, state: torch.Tensor) -> torch.Tensor:
        """Every statistic in reduced Gumbel units of its nominal episode maxima: [*b, S]."""
        location, scale = self.gumbel_.unbind(-1)
        stats = (self._raw_statistics(state) - location) / scale
        return torch.where(torch.isinf(state).flatten(-2).any(-1, keepdim=True), math.inf, stats)

    def _score_of(self, state: torch.Tensor) -> torch.Tensor:
        return self._statistics(state).amax(-1)

    def _run(self, z: torch.Tensor, episode: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """EWMA states [N, F, 1 + A] of every row, each episode run in time order from a zero state."""
        episodes = int(episode.max()) + 1 if len(step) else 0
        length = int(step.max()) + 1 if len(step) else 0
        padded = torch.zeros(episodes, length, z.shape[-1])
        padded[episode, step] = z
        states = torch.empty(episodes, length, z.shape[-1], 1 + len(self.smoothing))
        state = self.init_state(torch.Size([episodes]))
        for t in range(length):
            state = states[:, t] = self._advance(state, padded[:, t])
        return states[episode, step]

    def _states(self, data: Transitions) -> torch.Tensor:
        episode, step = episode_steps(data.episode)
        return self._run(self._features(data), episode, step)

    # ----------------------------------------------------------------------------------------- fitting
    def _fit(self, train: Transitions, validation: Transitions | None) -> None:
        """Whitening, EWMA spreads and Gumbel laws of the episode maxima on ``train`` (+ ``validation``):
        nominal episodes the PEDM never saw (:func:`torchrl_ood.fit_monitor` keeps them apart)."""
        if not self.base.is_fitted:
            raise NotFittedError("the base PEDM is not fitted: fit it on nominal data first, then fit the "
                                 "ResidualDetector on other nominal episodes")
        if (self.base.observation_dim_, self.base.action_dim_) != (self.observation_dim_, self.action_dim_):
            raise ValueError(f"the base PEDM was fitted on observation / action dims {self.base.observation_dim_} "
                             f"/ {self.base.action_dim_}, these transitions have {self.observation_dim_} / "
                             f"{self.action_dim_}")
        data = train if validation is None else _concat(train, validation)
        if data.episode.unique().numel() < 2:
            raise ValueError("need at least 2 nominal episodes to standardise the residuals: the laws of the "
                             "statistics' episode maxima are fitted on episodes the whitening was not estimated on")
        data, finite = self._finite_inputs(data)
        if finite is not None:
            raise ValueError(f"{int((~finite).sum())} nominal transitions hold NaN/Inf: standardise on finite data")
        episode, step = episode_steps(data.episode)
        with torch.no_grad():
            parts = [self._residuals(data.select(slice(i, i + _CHUNK))) for i in range(0, len(data), _CHUNK)]
        w, directions = (torch.cat(p) for p in zip(*parts))
        if not torch.isfinite(w).all():
            raise ValueError("the base PEDM cannot judge some nominal transitions (non-finite prediction, or an "
                             f"input more than {MAX_INPUT_Z:g} training standard deviations out)")
        maxima = []
        for fold in (0, 1):  # cross-fitting: each half's maxima under the statistics estimated on the other half
            inside = episode % 2 == fold
            self._standardise(w[inside], directions[inside], *episode_steps(episode[inside]))
            maxima.append(self._episode_statistic_maxima(w[~inside], directions[~inside],
                                                         *episode_steps(episode[~inside])))
        self._standardise(w, directions, episode, step)
        self.gumbel_ = _gumbel_fit(torch.cat(maxima))

    def _standardise(self, w: torch.Tensor, directions: torch.Tensor, episode: torch.Tensor,
                     step: torch.Tensor) -> None:
        """Whitening, the scalars' means and EWMA spreads, and the MEWMA precisions, estimated on nominal rows."""
        self.residual_mean_ = w.mean(0)
        self.residual_cholesky_ = torch.linalg.cholesky(_shrunk_covariance(w))
        self.scalar_mean_ = None
        self.scalar_mean_ = self._whiten(w, directions)[:, :_R].double().mean(0)
        smoothed = self._run(self._whiten(w, directions).cpu(), episode, step)[..., 1:].double()  # [N, F, A]
        self.scalar_scale_ = smoothed[:, :_R].square().mean(0).sqrt().clamp_min(_TINY).float()
        dims = smoothed.shape[1] - _R
        self.mewma_precision_ = torch.stack([
            torch.linalg.inv(_shrunk_covariance(smoothed[:, _R:, a], centred=False)).float()
            for a in range(len(self.smoothing))]) if self.smoothing else torch.empty(0, dims, dims)  # ("step",) only

    def _episode_statistic_maxima(self, w: torch.Tensor, directions: torch.Tensor, episode: torch.Tensor,
                                  step: torch.Tensor) -> torch.Tensor:
        """Each episode's maximum of every raw statistic [E, S] under the current standardisation."""
        stats = self._raw_statistics(self._run(self._whiten(w, directions).cpu(), episode, step))
        return torch.full((int(episode.max()) + 1, stats.shape[1]), -math.inf).scatter_reduce_(
            0, episode.unsqueeze(-1).expand_as(stats), stats, "amax")

    # ----------------------------------------------------------------------------------------- scoring
    def _safe_score(self, data: Transitions) -> torch.Tensor:
        """The alarm statistic of every transition, each episode (``data.episode``) run in its rows' order."""
        return self._guard_scores(self._score_of(self._states(data)), None)

    def attribute(self, transitions: TensorDictBase) -> torch.Tensor:
        """Each state dimension's share of the residual at every step: [*batch, observation_dim] (rows sum to 1):
        the dimensions the model mispredicts, not the corrupted input (see the module docstring)."""
        self._require_fitted()
        data = read_transitions(transitions, self.keys)
        return self.state_attribution(self._states(data)).reshape(*transitions.batch_size, -1)

    def state_attribution(self, state: torch.Tensor) -> torch.Tensor:
        """Attribution [*batch, observation_dim] from an online state [*batch, F, 1 + A] (see the module docstring):
        the residual of the time scale whose ``"step"`` / ``"mewma"`` statistic is largest, as L E, per dimension
        over its nominal spread; uniform on a latched (+inf) state."""
        if not self.supports_attribution:
            raise ValueError("attribution needs the 'step' or 'mewma' statistic (the residual vector)")
        names, stats = self.statistic_names, self._statistics(state)
        columns = [(0, names.index("step"))] if "step" in names else []
        if "mewma" in self.statistics:
            columns += [(1 + a, names.index(f"mewma@{w:g}")) for a, w in enumerate(self.smoothing)]
        best = stats[..., [s for _, s in columns]].nan_to_num(posinf=0.0).argmax(-1, keepdim=True)  # [*b, 1]
        column = torch.tensor([c for c, _ in columns])[best]
        r = state[..., _R:, :].gather(-1, column.unsqueeze(-2).expand(*state.shape[:-2], self.observation_dim_, 1))
        scale = self.residual_cholesky_.square().sum(-1).sqrt()  # the nominal spread of each w_i
        per_dim = ((self.residual_cholesky_.float() @ r).squeeze(-1) / scale.float()).square()
        latched = torch.isinf(state).flatten(-2).any(-1, keepdim=True) | ~torch.isfinite(per_dim).all(-1, True)
        per_dim = torch.where(latched, torch.ones_like(per_dim), per_dim)
        total = per_dim.sum(-1, keepdim=True)
        shares = per_dim / total.clamp_min(1e-30)
        return torch.where(total > 0, shares, torch.full_like(shares, 1.0 / per_dim.shape[-1]))

    def step_scorer(self, batch_shape: torch.Size, backend: str | None = None):
        """:meth:`score_step` without its per-call checks, for finite float32 inputs on the detector's device (see
        :meth:`OODDetector.step_scorer`). ``backend``: ``"numpy"`` (the default on CPU, a fixed sequence of numpy
        operations: :mod:`~torchrl_ood.detectors.residual_step`) or ``"torch"`` (any device)."""
        self._require_fitted()
        backend = backend or ("numpy" if self.device.type == "cpu" else "torch")
        if backend not in ("torch", "numpy") or (backend == "numpy" and self.device.type != "cpu"):
            raise ValueError(f"ResidualDetector's step scorers are 'torch' (any device) and 'numpy' (CPU), got "
                             f"backend={backend!r} on {self.device}")
        if backend == "numpy":
            return numpy_residual_scorer(self, torch.Size(batch_shape).numel(), torch.Size(batch_shape))
        batch = torch.Size(batch_shape)
        n = batch.numel()
        ensemble = self._ensemble64()

        def step(observation, action, next_observation, state=None):
            if state is None:
                state = self.init_state(batch)
            data = Transitions(observation.reshape(n, -1), action.reshape(n, -1), next_observation.reshape(n, -1),
                               None)
            with torch.no_grad():
                z = self._whiten(*self._residuals(data, ensemble)).cpu()
                state = self._advance(state.reshape(n, *state.shape[-2:]), z)
            return self._score_of(state).reshape(batch), state.reshape(*batch, *state.shape[-2:])

        return step

    def score_step(self, observation, action, next_observation, state=None):
        """Advance every sub-env's statistics by one step: returns (score [*batch], new state [*batch, F, 1 + A])."""
        self._require_fitted()
        batch = observation.shape[:-1]
        if state is None:
            state = self.init_state(batch)
        n = batch.numel()
        data = Transitions(observation.reshape(n, -1).float(), action.reshape(n, -1).float(),
                           next_observation.reshape(n, -1).float(), sub_env_index(n))
        state = self._advance(state.reshape(n, *state.shape[-2:]), self._features(data))
        return self._guard_scores(self._score_of(state), None).reshape(batch), state.reshape(*batch, *state.shape[-2:])

    # ----------------------------------------------------------------------------------------- persistence
    _FITTED = ("residual_mean_", "residual_cholesky_", "scalar_mean_", "scalar_scale_", "mewma_precision_", "gumbel_")

    def _state_tensors(self) -> dict[str, torch.Tensor]:
        tensors = self._base_state_tensors()
        tensors.update({name.rstrip("_"): getattr(self, name).contiguous() for name in self._FITTED})
        return tensors

    def _load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        self._restore_base_dims()
        self._check_header(tensors)
        self._load_base_state_tensors(tensors)
        for name in self._FITTED:
            setattr(self, name, tensors[name.rstrip("_")])

    def _check_header(self, tensors: dict[str, torch.Tensor]) -> None:
        """``ValueError`` naming the first tensor whose shape disagrees with the parameters (``statistics``,
        ``smoothing``) and dims of the header: digests prove a file unchanged since written, not consistent."""
        dims = (self.observation_dim_, self.action_dim_)
        if (self.base.observation_dim_, self.base.action_dim_) != dims:
            raise ValueError(f"the base PEDM's dims {self.base.observation_dim_} / {self.base.action_dim_} differ from "
                             f"the monitor's {dims[0]} / {dims[1]}")
        d, a = dims[0], len(self.smoothing)
        expected = {"residual_mean": (d,), "residual_cholesky": (d, d), "scalar_mean": (_R,), "scalar_scale": (_R, a),
                    "mewma_precision": (a, d, d), "gumbel": (len(self.statistic_names), 2)}
        for name, shape in expected.items():
            if name not in tensors:
                raise ValueError(f"no {name!r} tensor: not a checkpoint of this ResidualDetector version")
            if tuple(tensors[name].shape) != shape:
                raise ValueError(f"{name!r} has shape {list(tensors[name].shape)}, but statistics {self.statistics} "
                                 f"and smoothing {self.smoothing} on {d} state dims need {list(shape)}")


def _shrunk_covariance(x: torch.Tensor, centred: bool = True) -> torch.Tensor:
    """Covariance (``centred``) or second moment of the rows of ``x`` [N, D], shrunk by :data:`SHRINKAGE` towards its
    diagonal, with every variance floored at that share of the mean variance: invertible even for a constant dim."""
    x = x.double()
    cov = torch.cov(x.T, correction=1).reshape(x.shape[-1], -1) if centred else x.T @ x / len(x)
    diag = cov.diagonal().clamp_min(SHRINKAGE * cov.diagonal().mean().clamp_min(_TINY))
    return (1.0 - SHRINKAGE) * cov + torch.diag_embed(SHRINKAGE * cov.diagonal() + (diag - cov.diagonal()))


def _gumbel_fit(maxima: torch.Tensor) -> torch.Tensor:
    """Location and scale [S, 2] of a Gumbel law fitted to episode maxima [E, S] by its moments (mean and standard
    deviation; see the module docstring)."""
    maxima = maxima.double()
    scale = (maxima.std(0) * math.sqrt(6.0) / math.pi).clamp_min(_TINY)
    return torch.stack([maxima.mean(0) - _EULER * scale, scale], -1).float()


def _concat(a: Transitions, b: Transitions) -> Transitions:
    """Two transition sets as one, with ``b``'s episodes renumbered after ``a``'s."""
    offset = int(a.episode.max()) + 1 if len(a) else 0
    return Transitions(*(torch.cat([x, y]) for x, y in zip(a[:3], b[:3])), torch.cat([a.episode, b.episode + offset]))
