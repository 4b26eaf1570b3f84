"""Residual monitor: the *signed, whitened* prediction residual of a PEDM ensemble, accumulated over the episode.

PEDM's score measures how *large* the prediction error is. A fault that makes the system calmer (a weaker
actuator, a heavier body) lowers that error with the motion, and the score falls. The residual vector
e = (s' - s) - prediction carries more: under such a fault the realised motion is systematically *smaller than
predicted along the predicted motion*; under an offset it is biased in a fixed direction. Per step, from the
ensemble's mixture mean m(s, a) and total predictive variance v (mean member variance + member disagreement) in
PEDM's normalised units, with w = e / sqrt(v) the whitened residual:

- ``"magnitude"``: (mean_i w_i^2)^(1/3) (the cube root makes a chi^2 / D nearly normal, Wilson-Hilferty),
  two-sided: it rises under a disturbance and falls under a calmer system;
- ``"motion"``: the projection of w on the whitened predicted motion, <w, u> / |u| with u = (predicted s' - s) / sqrt(v);
- ``"action"``: the projection on the whitened predicted *action effect* m(s, a) - m(s, 0) (one more batched
  forward pass): a weaker or stronger actuator scales exactly this part of the motion;
- ``"offset"``: every w_i (one feature per state dimension): biases and drifts.

Each feature is standardised by its nominal mean and standard deviation and smoothed by EWMAs
E_t = (1 - alpha) E_{t-1} + alpha z_t (E_0 = 0) for every ``alphas``: 1 is the per-step value itself (abrupt
faults), small alphas accumulate weak sustained evidence (a calmer system). The smoothed EWMAs see each z_t
clipped to ``[-clip, clip]`` (Huber-style: a rare large nominal residual cannot dominate a slow statistic). The
statistics are |E| of the scalar features and, for the offsets, one multivariate EWMA statistic per alpha: the
root mean square over dimensions of E_i / (its nominal rms). Nominal residuals are autocorrelated and
heavy-tailed, so theory does not say how far each statistic strays in a nominal episode: each is divided by the
median, over the nominal episodes, of its episode maximum, so that every statistic reaches about 1 in a typical
nominal episode and none dominates the alarm by its tail alone. The score is the largest of them: it is high
when any signed residual statistic, at any time scale, leaves its nominal range. The threshold comes from
:class:`~torchrl_ood.detectors.episode_calibration.EpisodeCalibration` (per-episode false-alarm rate: the conformal order
statistic of nominal episode maxima). Standardise and calibrate on *different* nominal episodes, neither used
to train the ensemble: :func:`torchrl_ood.fit_monitor` does it.

Attribution: with the ``"offset"`` feature, :meth:`ResidualDetector.attribute` (and ``OODTransform`` online, as
``("next", "ood_attribution")``) gives each state dimension's share (summing to 1) of the multivariate offset
statistic at that step (at its largest time scale): the dimensions of the state *change* whose whitened residual
left its nominal range, i.e. what the model mispredicts — not the input that caused it. A physics fault shows where
it acts (a stronger actuator on s_1: s_1). A sensor fault on s_k shows at s_k at its onset (the reported s_k jumps),
then at the dimensions whose predicted motion depends on s_k: the corrupted *input* s_k makes the model mispredict
them (tests/test_monitor_faults.py: an offset on s_0 of a system where s_0 drives s_2: s_0 at the onset in 6/6
episodes, then s_2 on 282 of 288 flagged steps).

Online use in ``OODTransform`` keeps one [features, alphas] state per sub-env, reset with the episode (partial
resets included); offline ``score(td)`` runs each episode in time order (as :class:`SequentialDetector`) and
equals the online values within ``SCORE_TOLERANCE`` (the features are computed in float64, see
``_ensemble64``).

Safety: a step the model cannot judge scores ``+inf`` (flagged), and every statistic of its episode then stays
``+inf`` (latched) until the episode is reset — one unjudgeable value is an alarm for the rest of the episode,
online and offline alike. Unjudgeable: NaN/Inf in s, a or s'; an s or a more than :data:`MAX_INPUT_Z` training
standard deviations out (the members' disagreement grows with such an input and would whiten the residual back
to a nominal size; in float32 the predicted variance overflows from about 2e19, whitening it to 0); a predicted
mean or variance that is not finite.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood import PEDM, ResidualDetector
    >>> def episodes(n, seed, gain=1.0):
    ...     g = torch.Generator().manual_seed(seed)
    ...     obs, act = torch.randn(n, 60, 2, generator=g), torch.randn(n, 60, 1, generator=g)
    ...     nxt = obs + gain * act + 0.05 * torch.randn(n, 60, 2, generator=g)
    ...     return TensorDict({"observation": obs, "action": act, "next": {"observation": nxt}}, [n, 60])
    >>> pedm = PEDM.fit(episodes(8, 0), hidden=(32,), max_epochs=30, progress=False)
    >>> monitor = ResidualDetector(pedm).fit(episodes(10, 1)).calibrate(episodes(20, 2), target=0.05)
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
from torchrl_ood.detectors.wrapped import BaseWrapper, base_spec, resolve_base

FEATURES = ("magnitude", "motion", "action", "offset")
ALPHAS = (1.0, 0.3, 0.1, 0.03, 0.01)
_CHUNK = 8192
_TINY = 1e-6
#: An input (s or a) farther than this many training standard deviations from the training mean scores +inf:
#: the model cannot judge it (no sensor or actuator reading is nominal a million standard deviations out).
MAX_INPUT_Z = 1e6


class ResidualDetector(BaseWrapper, EpisodeCalibration, OODDetector):
    """Multi-scale EWMAs of standardised signed residual features of a fitted PEDM (see the module docstring).

    Args:
        base: the fitted :class:`PEDM` whose ensemble predicts (its mean and variance only: no particles). The
            dict form is what ``get_params`` returns and checkpoints store.
        alphas: EWMA weights of the newest step, each in (0, 1] (1: the per-step features themselves).
        features: any of ``"magnitude"``, ``"motion"``, ``"action"``, ``"offset"`` (in that order).
        clip: bound on the standardised per-step features that enter the smoothed (alpha < 1) EWMAs; None: none.

    Fitted attributes: ``feature_mean_``, ``feature_std_`` [F] (nominal per-step features; ``"offset"`` counts
    one per state dimension), ``offset_rms_`` [D, A] (nominal rms of the offsets' EWMAs) and ``statistic_scale_``
    [S, A] (median over nominal episodes of each statistic's episode maximum), A alphas; ``threshold_`` after
    :meth:`calibrate`.

    Example:
        >>> from torchrl_ood import ResidualDetector
        >>> ResidualDetector.fit  # doctest: +ELLIPSIS
        <function ...>
    """

    sequential = True

    def __init__(self, base: PEDM | dict, alphas: Sequence[float] = ALPHAS, features: Sequence[str] = FEATURES,
                 clip: float | None = 2.0):
        base, pending_dims = resolve_base(base, PEDM, "a fitted PEDM (its ensemble predicts the residual)")
        super().__init__(base.observation_key, base.action_key, base.next_observation_key, base.score_key)
        alphas = [float(a) for a in alphas]
        if not alphas or not all(0.0 < a <= 1.0 for a in alphas):
            raise ValueError(f"alphas must be a non-empty list of values in (0, 1], got {alphas}")
        unknown = [f for f in features if f not in FEATURES]
        if unknown or not features:
            raise ValueError(f"unknown or no features {list(features)}; valid: {', '.join(FEATURES)}")
        self.base = base
        self.alphas = alphas
        alpha_tensor = torch.tensor(alphas)
        self._alpha_tensors = alpha_tensor, 1.0 - alpha_tensor, alpha_tensor < 1.0
        self.features = [f for f in FEATURES if f in features]
        if clip is not None and not clip > 0:
            raise ValueError(f"clip must be > 0 (or None), got {clip}")
        self.clip = None if clip is None else float(clip)
        self.feature_mean_: torch.Tensor | None = None
        self.feature_std_: torch.Tensor | None = None
        self.statistic_scale_: torch.Tensor | None = None
        self.offset_rms_: torch.Tensor | None = None
        self._pending_base_dims = pending_dims
        self._cache64 = None

    # ----------------------------------------------------------------------------------------- parameters
    def get_params(self) -> dict[str, Any]:
        """Constructor arguments, JSON-friendly: ``base`` is given as its spec (class, params, dims, threshold)."""
        return {"base": base_spec(self.base), "alphas": list(self.alphas), "features": list(self.features),
                "clip": self.clip}

    @property
    def supports_attribution(self) -> bool:
        return "offset" in self.features

    def _require_fitted(self):
        super()._require_fitted()
        if self.statistic_scale_ is None:
            raise NotFittedError("this ResidualDetector is not fitted yet: call fit(nominal transitions) first")

    # ----------------------------------------------------------------------------------------- features
    def _ensemble64(self):
        """The base ensemble's layers in float64 (first layer with its input z-scoring folded in) and its
        log-variance bounds: cached, rebuilt when a source tensor changes.

        The features run in float64 because they cancel: the action effect m(s, a) - m(s, 0) and the projections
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

    def _raw_features(self, data: Transitions, ensemble=None) -> torch.Tensor:
        """Per-step residual features [N, F] (float64) of finite transitions (see the module docstring)."""
        b, n = self.base, len(data)
        params, bounds = self._ensemble64() if ensemble is None else ensemble
        x = torch.cat([data.observation, data.action], -1).double()
        if "action" in self.features:  # the same states with zero action, in the same batched forward pass
            x = torch.cat([x, torch.cat([data.observation.double(), torch.zeros_like(data.action, dtype=x.dtype)],
                                        -1)])
        mean, logvar = gaussian_output(x.unsqueeze(0).expand(b.members, -1, -1), params, bounds, b.observation_dim_,
                                       inplace=True)
        var = logvar.exp()
        m = mean[:, :n].mean(0)
        sd = (var[:, :n].mean(0) + mean[:, :n].var(0, unbiased=False)).sqrt().clamp_min(_TINY)
        w = (b._targets(data).double() - m) / sd
        out = []
        if "magnitude" in self.features:
            out.append(w.square().mean(-1).pow(1.0 / 3.0))  # Wilson-Hilferty: a chi^2 / D near normal
        directions = []
        if "motion" in self.features:
            directions.append(m + (b.delta_mean / b.delta_std).double())
        if "action" in self.features:
            directions.append(m - mean[:, n:].mean(0))
        if directions:  # both projections in one pass: [N, P, D]
            u = torch.stack(directions, -2) / sd.unsqueeze(-2)
            out += list(((w.unsqueeze(-2) * u).sum(-1) / u.norm(dim=-1).clamp_min(_TINY)).unbind(-1))
        out = [f.unsqueeze(-1) for f in out]
        if "offset" in self.features:
            out.append(w)
        out = torch.cat(out, -1)
        # No evidence of nominal behaviour, so the whole row is +inf ("maximally anomalous"): an input so far out
        # (> MAX_INPUT_Z training stds) that the members' disagreement, which grows with it, would whiten the
        # residual back to nominal size (or, in float32 from about 2e19, overflow and whiten it to 0), or any
        # NaN / Inf in the prediction or on the way
        far = ((torch.cat([data.observation, data.action], -1) - b.input_mean) / b.input_std).abs() > MAX_INPUT_Z
        finite = torch.isfinite(torch.cat([out, m, sd], -1)).all(-1, keepdim=True)
        return torch.where(finite & ~far.any(-1, keepdim=True), out, math.inf)

    def _features(self, data: Transitions) -> torch.Tensor:
        """Standardised features [N, F] (float32) of any transitions; +inf where s, a or s' is non-finite."""
        data, finite = self._finite_inputs(data)
        with torch.no_grad():
            if len(data) <= _CHUNK:  # one env step, or a small batch
                raw = self._raw_features(data) if len(data) else self._empty_features()
            else:
                raw = torch.cat([self._raw_features(data.select(slice(i, i + _CHUNK)))
                                 for i in range(0, len(data), _CHUNK)])
        z = raw if self.feature_mean_ is None else (raw - self.feature_mean_) / self.feature_std_
        # keep inf as inf (a bare nan_to_num turns it into 3.4e38, a finite value the EWMAs would not latch)
        z = z.float().cpu().nan_to_num(nan=math.inf, posinf=math.inf, neginf=-math.inf)
        if finite is not None:
            z = torch.where(finite.cpu().unsqueeze(-1), z, math.inf)
        return z

    def _empty_features(self) -> torch.Tensor:
        width = len(self.features) + (self.observation_dim_ - 1 if "offset" in self.features else 0)
        return torch.empty(0, width, dtype=torch.float64, device=self.device)

    # ----------------------------------------------------------------------------------------- statistic
    def init_state(self, batch_shape: torch.Size) -> torch.Tensor:
        """EWMA state [*batch, F, A] of ``batch_shape`` new episodes (zeros: the nominal mean)."""
        width = len(self.features) + (self.observation_dim_ - 1 if "offset" in self.features else 0)
        return torch.zeros(*batch_shape, width, len(self.alphas))

    def reset_state(self, state: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        if mask is None:
            return torch.zeros_like(state)
        return state.masked_fill(mask.reshape(state.shape[:-2]).cpu()[..., None, None], 0.0)

    def _advance(self, state: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """One EWMA step: ``state`` [*b, F, A], ``z`` [*b, F] -> new state. A step with any non-finite feature
        sets every statistic of its sub-env to +inf, which stays (latched) until the episode is reset."""
        alphas, keep, smoothed = self._alpha_tensors
        bad = ~torch.isfinite(z).all(-1) | torch.isinf(state).flatten(-2).any(-1)
        z = z.unsqueeze(-1).expand(*z.shape, len(self.alphas))
        if self.clip is not None:  # the smoothed statistics see bounded steps; the per-step one the raw value
            z = torch.where(smoothed, z.clamp(-self.clip, self.clip), z)
        state = keep * state + alphas * z
        return torch.where(bad[..., None, None], math.inf, state)

    def _n_scalar(self) -> int:
        return len(self.features) - ("offset" in self.features)

    def _raw_statistics(self, state: torch.Tensor) -> torch.Tensor:
        """Unscaled statistics [*b, S, A]: |E| of each scalar feature, then (with ``"offset"``) the root mean
        square over dimensions of the offsets' E_i / nominal rms_i (a multivariate EWMA, one statistic)."""
        k = self._n_scalar()
        stats = [state[..., :k, :].abs()]
        if "offset" in self.features:
            stats.append(self._offset_terms(state).mean(-2, keepdim=True).sqrt())
        return torch.cat(stats, -2)

    def _offset_terms(self, state: torch.Tensor) -> torch.Tensor:
        """(E_i / nominal rms_i)^2 of every offset dimension: [*b, D, A]."""
        return (state[..., self._n_scalar():, :] / self.offset_rms_).square()

    def _statistics(self, state: torch.Tensor) -> torch.Tensor:
        """Every statistic on its nominal scale: [*b, S, A]."""
        return self._raw_statistics(state) / self.statistic_scale_

    def _score_of(self, state: torch.Tensor) -> torch.Tensor:
        return self._statistics(state).flatten(-2).amax(-1)

    def _run(self, z: torch.Tensor, episode: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
        """EWMA states [N, F, A] of every row, each episode run in time order from a zero state."""
        episodes = int(episode.max()) + 1 if len(step) else 0
        length = int(step.max()) + 1 if len(step) else 0
        padded = torch.zeros(episodes, length, z.shape[-1])
        padded[episode, step] = z
        states = torch.empty(episodes, length, z.shape[-1], len(self.alphas))
        state = self.init_state(torch.Size([episodes]))
        for t in range(length):
            state = states[:, t] = self._advance(state, padded[:, t])
        return states[episode, step]

    def _states(self, data: Transitions) -> torch.Tensor:
        episode, step = episode_steps(data.episode)
        return self._run(self._features(data), episode, step)

    # ----------------------------------------------------------------------------------------- fitting
    def _fit(self, train: Transitions, validation: Transitions | None) -> None:
        """Nominal feature mean / std and EWMA scales on ``train`` (+ ``validation``): episodes PEDM never saw."""
        if not self.base.is_fitted:
            raise NotFittedError("the base PEDM is not fitted: fit it on nominal data first, then fit the "
                                 "ResidualDetector on other nominal episodes")
        if (self.base.observation_dim_, self.base.action_dim_) != (self.observation_dim_, self.action_dim_):
            raise ValueError(f"the base PEDM was fitted on observation / action dims {self.base.observation_dim_} "
                             f"/ {self.base.action_dim_}, these transitions have {self.observation_dim_} / "
                             f"{self.action_dim_}")
        data = train if validation is None else _concat(train, validation)
        if len(data) < 2:
            raise ValueError("need at least 2 nominal transitions to standardise the residual features")
        self.feature_mean_ = self.feature_std_ = None
        raw = self._features(data).double()
        self.feature_mean_ = raw.mean(0)
        self.feature_std_ = raw.std(0).clamp_min(_TINY)
        episode, step = episode_steps(data.episode)
        z = ((raw - self.feature_mean_) / self.feature_std_).float()
        states = self._run(z, episode, step)
        k = self._n_scalar()
        self.offset_rms_ = states[:, k:].square().mean(0).sqrt().clamp_min(_TINY)
        stats = self._raw_statistics(states).flatten(1)  # [N, S * A]
        index = episode.unsqueeze(-1).expand_as(stats)
        maxima = torch.zeros(int(episode.max()) + 1, stats.shape[1]).scatter_reduce_(0, index, stats, "amax")
        self.statistic_scale_ = maxima.median(0).values.reshape(-1, len(self.alphas)).clamp_min(_TINY)

    # ----------------------------------------------------------------------------------------- scoring
    def _safe_score(self, data: Transitions) -> torch.Tensor:
        """The alarm statistic of every transition, each episode (``data.episode``) run in its rows' order."""
        return self._guard_scores(self._score_of(self._states(data)), None)

    def attribute(self, transitions: TensorDictBase) -> torch.Tensor:
        """Each state dimension's share of the residual offset statistic at every step: [*batch, observation_dim]
        (rows sum to 1): the dimensions the model mispredicts, not the corrupted input (see the module docstring)."""
        self._require_fitted()
        data = read_transitions(transitions, self.keys)
        return self.state_attribution(self._states(data)).reshape(*transitions.batch_size, -1)

    def state_attribution(self, state: torch.Tensor) -> torch.Tensor:
        """Attribution [*batch, observation_dim] from an online state [*batch, F, A] (see the module docstring)."""
        if not self.supports_attribution:
            raise ValueError("attribution needs the 'offset' feature (one residual statistic per dimension)")
        terms = self._offset_terms(state)  # [*b, D, A]: each dimension's part of the multivariate statistic
        per_dim = terms.gather(-1, terms.sum(-2, keepdim=True).argmax(-1, keepdim=True).expand(*terms.shape[:-1], 1))
        per_dim = per_dim.squeeze(-1).nan_to_num(nan=1.0, posinf=1.0).clamp_max(1e30)
        latched = torch.isinf(state).flatten(-2).any(-1, keepdim=True)
        per_dim = torch.where(latched, torch.ones_like(per_dim), per_dim)
        total = per_dim.sum(-1, keepdim=True)
        shares = per_dim / total.clamp_min(1e-30)
        return torch.where(total > 0, shares, torch.full_like(shares, 1.0 / per_dim.shape[-1]))

    def step_scorer(self, batch_shape: torch.Size, backend: str = "torch"):
        """:meth:`score_step` without its per-call checks, for finite float32 inputs on the detector's device (see
        :meth:`OODDetector.step_scorer`): the ensemble's first layer and the standardisation are hoisted here."""
        self._require_fitted()
        if backend != "torch":
            raise ValueError(f"ResidualDetector has only the 'torch' step scorer, got backend={backend!r}")
        batch = torch.Size(batch_shape)
        n = batch.numel()
        ensemble = self._ensemble64()
        mean, std = self.feature_mean_.to(self.device), self.feature_std_.to(self.device)

        def step(observation, action, next_observation, state=None):
            if state is None:
                state = self.init_state(batch)
            data = Transitions(observation.reshape(n, -1), action.reshape(n, -1), next_observation.reshape(n, -1),
                               None)
            with torch.no_grad():
                z = ((self._raw_features(data, ensemble) - mean) / std).float().cpu()
                state = self._advance(state.reshape(n, *state.shape[-2:]), z)
            return self._score_of(state).reshape(batch), state.reshape(*batch, *state.shape[-2:])

        return step

    def score_step(self, observation, action, next_observation, state=None):
        """Advance every sub-env's EWMAs by one step: returns (score [*batch], new state [*batch, F, A])."""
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
    def _state_tensors(self) -> dict[str, torch.Tensor]:
        tensors = self._base_state_tensors()
        tensors["standardisation"] = torch.stack([self.feature_mean_, self.feature_std_])
        tensors["statistic_scale"] = self.statistic_scale_
        if self.offset_rms_ is not None:
            tensors["offset_rms"] = self.offset_rms_
        return tensors

    def _load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        self._restore_base_dims()
        self._check_header(tensors)
        self._load_base_state_tensors(tensors)
        self.feature_mean_, self.feature_std_ = tensors["standardisation"].double().unbind(0)
        self.statistic_scale_ = tensors["statistic_scale"].float()
        self.offset_rms_ = tensors.get("offset_rms")

    def _check_header(self, tensors: dict[str, torch.Tensor]) -> None:
        """``ValueError`` naming the first tensor whose shape disagrees with the parameters (``features``,
        ``alphas``) and dims of the header: digests prove a file unchanged since written, not consistent."""
        dims = (self.observation_dim_, self.action_dim_)
        if (self.base.observation_dim_, self.base.action_dim_) != dims:
            raise ValueError(f"the base PEDM's dims {self.base.observation_dim_} / {self.base.action_dim_} differ from "
                             f"the monitor's {dims[0]} / {dims[1]}")
        width, n_alphas = self.init_state(torch.Size()).shape
        expected = {"standardisation": (2, width), "statistic_scale": (self._n_scalar() + ("offset" in self.features),
                                                                        n_alphas)}
        if "offset" in self.features:
            expected["offset_rms"] = (self.observation_dim_, n_alphas)
        for name, shape in expected.items():
            if name not in tensors:
                raise ValueError(f"no {name!r} tensor (features {self.features}, {n_alphas} alphas need one)")
            if tuple(tensors[name].shape) != shape:
                raise ValueError(f"{name!r} has shape {list(tensors[name].shape)}, but features {self.features} "
                                 f"and {n_alphas} alphas on {dims[0]} state dims need {list(shape)}")
        if "offset_rms" in tensors and "offset" not in self.features:
            raise ValueError(f"the file holds offset statistics but its features {self.features} have no 'offset'")


def _concat(a: Transitions, b: Transitions) -> Transitions:
    """Two transition sets as one, with ``b``'s episodes renumbered after ``a``'s."""
    offset = int(a.episode.max()) + 1 if len(a) else 0
    return Transitions(*(torch.cat([x, y]) for x, y in zip(a[:3], b[:3])), torch.cat([a.episode, b.episode + offset]))
