"""Sequential detection: accumulate any per-step detector's evidence over an episode (CUSUM, EWMA, window mean).

A per-step detector judges each transition alone; a perturbation that raises the score only a little per step
is then lost in the nominal spread. :class:`SequentialDetector` wraps a fitted per-step detector ("the base"),
standardises its log-score on nominal data,

    z_t = (log(score_t + eps) - mu) / sigma,

(``standardise="global"``: one mu, sigma over all nominal steps; ``standardise="step"``: mu_t, sigma_t per step
index t of the episode, for scores whose nominal level changes along an episode, e.g. an arm that moves, then
settles; steps seen in fewer than 2 nominal episodes use the global values) and turns the stream z_1, z_2, ... of one episode into a statistic that grows under a sustained shift:

- ``"cusum"`` (Page's one-sided CUSUM): S_t = max(0, S_{t-1} + z_t - drift), S_0 = 0. ``drift`` is the
  per-step allowance: a shift of the mean of z larger than ``drift`` makes S grow linearly, so the delay is
  about threshold / (shift - drift) steps; under nominal data S stays near 0.
- ``"ewma"``: E_t = (1 - alpha) E_{t-1} + alpha z_t, E_0 = 0.
- ``"window"``: the mean of the last ``window`` values of z (missing values before the episode's start count
  as 0, the nominal mean). ``window=1`` is the per-step detector itself (its score, monotonically
  re-expressed), which makes it easy to calibrate a per-step detector the same way for a fair comparison.

The statistic is the detector's score, so it plugs into everything built on :class:`OODDetector`:
``OODTransform`` keeps its state per sub-env and resets it with the episode (including partial resets of
batched envs); offline, ``score(td)`` runs over each episode in time order and equals the online values
within ``SCORE_TOLERANCE`` (float32 rounding).

Time order offline: episodes are found as everywhere in the package (``("collector", "traj_ids")`` or rows of
[E, T] split at ``("next", "done")``, see :func:`torchrl_ood.data.episode_ids`), and the transitions of one
episode must appear in time order (as in ``env.rollout`` outputs and collector batches; not in a shuffled
replay-buffer sample).

Calibration to a false-alarm probability per episode. ``calibrate(nominal, rule="episode_false_alarm",
target=0.05)`` takes the maximum of the statistic over each nominal episode and sets the threshold to the
ceil((n + 1)(1 - target))-th smallest of the n maxima: for a new nominal episode exchangeable with the
calibration episodes (same policy, same horizon), the probability that the statistic ever exceeds the
threshold is then at most ``target`` (the finite-sample, "conformal" form of the (1 - target)-quantile).
This needs n >= 1/target - 1 episodes (19 for 5 %); with fewer the threshold is the largest maximum and a
warning says the target is not guaranteed. :meth:`SequentialDetector.false_alarm_rate` reports the achieved
rate on held-out nominal episodes. The rate is per episode, so it depends on the episode length: calibrate on
episodes as long as the ones you will monitor. Fit ``mu``/``sigma`` and calibrate on nominal episodes the base
was *not* trained on (its training scores are optimistic).

Safety: a non-finite per-step score (the base's ``+inf`` for a NaN/Inf input) makes the statistic ``+inf`` at
that step, so the step is flagged; CUSUM and EWMA then stay ``+inf`` (latched) until the episode is reset, the
window mean for ``window`` steps. No NaN is ever produced.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood import PEDM, SequentialDetector
    >>> def episodes(n, seed):
    ...     g = torch.Generator().manual_seed(seed)
    ...     obs, act = torch.randn(n, 50, 3, generator=g), torch.randn(n, 50, 1, generator=g)
    ...     return TensorDict({"observation": obs, "action": act, "next": {"observation": obs + 0.1 * act}}, [n, 50])
    >>> pedm = PEDM.fit(episodes(4, 0), hidden=(16,), max_epochs=2, particles=20, progress=False)
    >>> cusum = SequentialDetector(pedm, statistic="cusum", drift=0.5).fit(episodes(20, 1))
    >>> cusum = cusum.calibrate(episodes(20, 2), rule="episode_false_alarm", target=0.05)
    >>> cusum.score(episodes(2, 3)).shape, 0.0 <= cusum.false_alarm_rate(episodes(20, 4)) <= 1.0
    (torch.Size([2, 50]), True)
"""
from __future__ import annotations

import functools
import math
from typing import Any

import torch

from torchrl_ood.data import Transitions, episode_steps
from torchrl_ood.detectors.base import NotFittedError, OODDetector, StepScorer
from torchrl_ood.detectors.episode_calibration import EpisodeCalibration
from torchrl_ood.detectors.wrapped import BaseWrapper, base_spec, resolve_base

STATISTICS = ("cusum", "ewma", "window")
STANDARDISATIONS = ("global", "step")


class SequentialDetector(BaseWrapper, EpisodeCalibration, OODDetector):
    """CUSUM / EWMA / sliding-window mean over a fitted per-step detector's standardised log-scores.

    Args:
        base: the fitted per-step detector (PEDM or a baseline). The dict form is what ``get_params`` returns
            and checkpoints store (the base's class, parameters, dims and threshold); :meth:`OODDetector.load`
            uses it, users pass the detector.
        statistic: ``"cusum"``, ``"ewma"`` or ``"window"`` (see the module docstring).
        drift: CUSUM's per-step allowance k, in nominal standard deviations of the log-score (>= 0).
        alpha: EWMA's weight of the newest step, in (0, 1].
        window: length of the sliding window (>= 1).
        log_scores: standardise log(score + eps) (True; needs non-negative scores) or the raw score.
        standardise: ``"global"`` (one mean and standard deviation) or ``"step"`` (one per step index).
        eps: added before the log, so that a zero score stays finite.

    Fitted attributes: ``location_`` and ``scale_`` (float64 tensors: mean and standard deviation of the nominal
    per-step log-scores, one entry, or one per step index followed by the global values), ``threshold_`` and ``calibration_`` after :meth:`calibrate`.

    Example:
        >>> from torchrl_ood import SequentialDetector
        >>> SequentialDetector.fit  # doctest: +ELLIPSIS
        <function ...>
    """

    sequential = True

    def __init__(self, base: OODDetector | dict, statistic: str = "cusum", drift: float = 0.5, alpha: float = 0.1,
                 window: int = 10, log_scores: bool = True, eps: float = 1e-8, standardise: str = "global"):
        base, pending_dims = resolve_base(base, OODDetector, "a per-step OODDetector (PEDM or a baseline)")
        super().__init__(base.observation_key, base.action_key, base.next_observation_key, base.score_key)
        if statistic not in STATISTICS:
            raise ValueError(f"unknown statistic {statistic!r}; valid: {', '.join(STATISTICS)}")
        if not drift >= 0:
            raise ValueError(f"drift must be >= 0, got {drift}")
        if not 0 < alpha <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {alpha}")
        if int(window) < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if not eps >= 0:
            raise ValueError(f"eps must be >= 0, got {eps}")
        if standardise not in STANDARDISATIONS:
            raise ValueError(f"unknown standardise {standardise!r}; valid: {', '.join(STANDARDISATIONS)}")
        self.base = base
        self.statistic, self.drift, self.alpha, self.window = statistic, float(drift), float(alpha), int(window)
        self.log_scores, self.eps, self.standardise = bool(log_scores), float(eps), standardise
        self.location_: torch.Tensor | None = None
        self.scale_: torch.Tensor | None = None
        self._pending_base_dims = pending_dims

    # ----------------------------------------------------------------------------------------- parameters
    def get_params(self) -> dict[str, Any]:
        """Constructor arguments, JSON-friendly: ``base`` is given as its spec (class, params, dims, threshold)."""
        return {"base": base_spec(self.base), "statistic": self.statistic, "drift": self.drift, "alpha": self.alpha,
                "window": self.window, "log_scores": self.log_scores, "eps": self.eps,
                "standardise": self.standardise}

    # ----------------------------------------------------------------------------------------- fitting
    def _fit(self, train: Transitions, validation: Transitions | None) -> None:
        """``mu`` / ``sigma`` of the base's log-scores on nominal ``train`` (and ``validation``) transitions."""
        if not self.base.is_fitted:
            raise NotFittedError(f"the base {type(self.base).__name__} is not fitted: fit it on nominal data first, "
                                 "then fit the SequentialDetector on other nominal episodes")
        sets = [train] if validation is None else [train, validation]
        scores = torch.cat([self.base._safe_score(d) for d in sets]).double()
        steps = torch.cat([episode_steps(d.episode)[1] for d in sets])
        if not torch.isfinite(scores).all():
            raise ValueError(f"{int((~torch.isfinite(scores)).sum())} nominal per-step scores are NaN/Inf")
        if self.log_scores and bool((scores < 0).any()):
            raise ValueError(f"log_scores=True needs non-negative per-step scores, but {type(self.base).__name__} "
                             f"gave a minimum of {float(scores.min()):.4g}; use log_scores=False")
        values = torch.log(scores + self.eps) if self.log_scores else scores
        if values.numel() < 2:
            raise ValueError("need at least 2 nominal transitions to standardise the scores")
        location, scale = values.mean().reshape(1), values.std().reshape(1)
        if self.standardise == "step":
            count = torch.bincount(steps).double()
            total = torch.zeros_like(count).index_add_(0, steps, values)
            mean = total / count
            var = torch.zeros_like(count).index_add_(0, steps, (values - mean[steps]).square()) / (count - 1)
            seen = count >= 2
            location = torch.cat([torch.where(seen, mean, location), location])
            scale = torch.cat([torch.where(seen, var.sqrt(), scale), scale])
        self.location_, self.scale_ = location, scale.clamp_min(1e-12)

    def _require_fitted(self):
        super()._require_fitted()
        if self.location_ is None:
            raise NotFittedError("this SequentialDetector is not fitted yet: call fit(nominal transitions) first")

    # ----------------------------------------------------------------------------------------- the statistic
    def _standardise(self, scores: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """z (float32) of per-step scores at episode steps ``steps`` (same shape); NaN becomes +inf."""
        values = torch.log(scores + self.eps) if self.log_scores else scores
        index = steps.clamp_max(self.location_.numel() - 1)
        z = ((values - self.location_[index]) / self.scale_[index]).float()
        return torch.where(torch.isnan(z), math.inf, z)

    def _initial_state(self, batch_shape) -> torch.Tensor:
        width = self.window if self.statistic == "window" else 1
        return torch.zeros(*batch_shape, width)

    def _advance(self, state: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step of the statistic for every stream: ``state`` [*b, W], ``z`` [*b] -> (statistic [*b], state)."""
        if self.statistic == "cusum":
            state = (state + (z.unsqueeze(-1) - self.drift)).clamp_min(0.0)
        elif self.statistic == "ewma":
            state = (1.0 - self.alpha) * state + self.alpha * z.unsqueeze(-1)
        else:
            state = torch.cat([state[..., 1:], z.unsqueeze(-1)], -1)
        state = torch.where(torch.isnan(state), math.inf, state)  # e.g. +inf - inf inside a window
        return state.mean(-1), state

    # ----------------------------------------------------------------------------------------- offline
    def _safe_score(self, data: Transitions) -> torch.Tensor:
        """The statistic of every transition, each episode (``data.episode``) run in its rows' order."""
        episode, step = episode_steps(data.episode)
        z = self._standardise(self.base._safe_score(data), step)
        padded = torch.zeros(int(episode.max()) + 1 if len(step) else 0, int(step.max()) + 1 if len(step) else 0)
        padded[episode, step] = z
        out = torch.empty_like(padded)
        state = self._initial_state(padded.shape[:1])
        for t in range(padded.shape[1]):
            out[:, t], state = self._advance(state, padded[:, t])
        return self._guard_scores(out[episode, step], None)

    # ----------------------------------------------------------------------------------------- online
    def init_state(self, batch_shape: torch.Size):
        """(base's state, statistic state [*batch, W], step index [*batch]) for ``batch_shape`` new episodes."""
        return self.base.init_state(batch_shape), self._initial_state(batch_shape), torch.zeros(batch_shape, dtype=torch.long)

    def reset_state(self, state, mask: torch.Tensor | None):
        base_state, own, steps = state
        base_state = self.base.reset_state(base_state, mask)
        if mask is None:
            return base_state, torch.zeros_like(own), torch.zeros_like(steps)
        mask = mask.reshape(steps.shape).cpu()
        return base_state, own.masked_fill(mask.unsqueeze(-1), 0.0), steps.masked_fill(mask, 0)

    def score_step(self, observation, action, next_observation, state=None):
        """Advance every sub-env's statistic by one step: returns (statistic [*batch], new state)."""
        self._require_fitted()
        return self._advance_step(self.base.score_step, observation, action, next_observation, state)

    def step_scorer(self, batch_shape: torch.Size, backend: str = "torch") -> StepScorer:
        """:meth:`score_step` on the base detector's own lean scorer (see :meth:`OODDetector.step_scorer`)."""
        self._require_fitted()
        return functools.partial(self._advance_step, self.base.step_scorer(batch_shape, backend))

    def _advance_step(self, base_step: StepScorer, observation, action, next_observation, state):
        if state is None:
            state = self.init_state(observation.shape[:-1])
        base_state, own, steps = state
        scores, base_state = base_step(observation, action, next_observation, base_state)
        statistic, own = self._advance(own, self._standardise(self._guard_scores(scores, None), steps))
        return self._guard_scores(statistic, None), (base_state, own, steps + 1)

    # ----------------------------------------------------------------------------------------- persistence
    def _state_tensors(self) -> dict[str, torch.Tensor]:
        tensors = self._base_state_tensors()
        tensors["standardisation"] = torch.stack([self.location_, self.scale_])
        return tensors

    def _load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        self._restore_base_dims()
        self._load_base_state_tensors(tensors)
        self.location_, self.scale_ = tensors["standardisation"].double().unbind(0)
