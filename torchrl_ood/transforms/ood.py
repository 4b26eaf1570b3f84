"""``OODTransform``: score every transition of a TorchRL env and flag the out-of-distribution ones.

On each step the transform reads the root ``"observation"`` (s_t), the root ``"action"`` (a_t) and the next
``"observation"`` (s_{t+1}), asks its detector for a score and writes ``("next", "ood_score")`` (float32
[*batch, 1]) and ``("next", "ood_flag")`` (bool [*batch, 1], score > threshold). A detector that attributes its
score to observation dimensions (``detector.supports_attribution``, e.g. :class:`ResidualDetector`) also gets
``("next", "ood_attribution")`` (float32 [*batch, observation_dim], each dimension's share of the score); only then
is that entry declared in the spec. ``step_mdp`` moves the entries to the
root, where a fallback policy reads the flag at t+1. Reset writes the neutral values 0 / False (only for the
sub-envs being reset, in a partial reset) and resets the detector's per-sub-env state.

Composition. Put the transform *outermost*: after any observation transform (or s_t and s_{t+1} disagree), and
*above* any action perturbation, nested rather than in the same ``Compose`` (every transform of a Compose sees
the perturbed action)::

    env = TransformedEnv(TransformedEnv(base, ActionOffset(...)), OODTransform(detector), auto_unwrap=False)

so the detector scores the policy's own action, as the paper prescribes.

Attaching the transform to an env checks that the env has the detector's observation, next-observation and action
entries with the fitted dims (a ``ValueError`` naming the key otherwise), so a mismatch fails before the first step.

Per step the transform runs the detector's :meth:`~torchrl_ood.detectors.base.OODDetector.step_scorer`, built at
every reset (changes to the detector take effect at the next reset): the model's arithmetic plus one finiteness
check of the scores and, unless the scorer checks its inputs itself (``checks_inputs``), one of the inputs; the
attribution is the scorer's own where it keeps one (``last_attribution``); everything else hoisted to
construction and reset.

Safety inside a rollout: a transition with NaN/Inf in s, a or s' scores ``+inf`` and is flagged. A detector
*failure* is an exception from the detector (scoring, ``step_scorer``, ``init_state`` or ``reset_state``) or an
invalid score: NaN, ``-inf``, a shape other than the batch's, a non-floating dtype (floating dtypes such as float64
are valid and cast to float32). With ``fail_safe=True`` (default) a failure is not propagated: the step scores
``+inf``, is flagged and marked in ``("next", "ood_error")`` (bool [*batch, 1], True only on such steps), the error
is kept in ``errors`` (the most recent 100; ``error_count`` counts all of them) and warned about once. A failed
``init_state``/``reset_state`` leaves the affected sub-envs failing until their next successful reset.
``fail_safe=False`` raises instead. The ``ood_error`` entry is what makes failures visible where this object is
not: inside ``ParallelEnv`` workers, whose transform copies (and their ``error_count``) live in other processes,
``rollout["next", "ood_error"].sum()`` counts the failed steps in the parent.

Example:
    >>> from torchrl.envs import GymEnv
    >>> from torchrl_ood import PEDM, OODTransform
    >>> env = GymEnv("InvertedPendulum-v5")
    >>> data = env.rollout(100, break_when_any_done=False)
    >>> detector = PEDM.fit(data.unsqueeze(0).expand(2, -1).clone(), hidden=(16,), max_epochs=1, progress=False)
    >>> env = env.append_transform(OODTransform(detector.calibrate(data)))
    >>> td = env.rollout(5, break_when_any_done=False)  # random actions can tip the pole within 5 steps
    >>> td["next", "ood_score"].shape, td["next", "ood_flag"].dtype
    (torch.Size([5, 1]), torch.bool)
"""
from __future__ import annotations

import math
import warnings
from collections import deque

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Compose, Transform

from torchrl_ood.data import as_key
from torchrl_ood.detectors.base import NotFittedError, OODDetector, StepScorer

__all__ = ["OODTransform"]

_KEPT_ERRORS = 100  # detector errors kept in OODTransform.errors (the most recent ones)
_F32 = torch.float32


class _Online:
    """The detector's state of the running episodes, in a plain object: an ``nn.Module`` attribute costs a few
    microseconds to set, and a stateful detector returns a new state every step."""

    __slots__ = ("state",)

    def __init__(self):
        self.state = None


class OODTransform(Transform):
    """Writes ``ood_score``, ``ood_flag`` and ``ood_error`` for every step (see the module docstring).

    Args:
        detector: a fitted :class:`~torchrl_ood.detectors.base.OODDetector` (PEDM or a baseline).
        threshold: flag threshold; defaults to the detector's calibrated ``threshold_``.
        score_key, flag_key: names of the written entries (under ``"next"`` after a step).
        error_key: name of the detector-failure entry (``None``: not written).
        attribution_key: name of the attribution entry, written only for detectors that support it.
        fail_safe: on a detector failure inside a rollout, flag the step instead of raising.
        step_backend: the detector's per-step scorer: ``None`` (default) the detector's default (PEDM: ``"numpy"``
            where it computes the score, on CPU, otherwise ``"torch"``; see :mod:`torchrl_ood.detectors.pedm_step`),
            or a backend by name: ``"torch"``, or ``"numpy"`` where the detector offers it.

    Example:
        >>> from torchrl.envs import GymEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_ood import PEDM, OODTransform
        >>> env = GymEnv("InvertedPendulum-v5")
        >>> data = env.rollout(50, break_when_any_done=False).unsqueeze(0).expand(2, -1).clone()
        >>> detector = PEDM.fit(data, hidden=(8,), max_epochs=1, progress=False).calibrate(data)
        >>> env = env.append_transform(OODTransform(detector, threshold=1e6))
        >>> check_env_specs(env)  # ood_score / ood_flag / ood_error are declared in the observation spec
        >>> td = env.rollout(3, break_when_any_done=False)
        >>> bool(td["next", "ood_flag"].any()), bool(td["next", "ood_error"].any())
        (False, False)
    """

    def __init__(self, detector: OODDetector, threshold: float | None = None, score_key: str = "ood_score",
                 flag_key: str = "ood_flag", error_key: str | None = "ood_error", fail_safe: bool = True,
                 step_backend: str | None = None, attribution_key: str = "ood_attribution"):
        if not isinstance(detector, OODDetector):
            raise TypeError(f"detector must be an OODDetector (PEDM or a baseline), got {type(detector).__name__}")
        if not detector.is_fitted:
            raise NotFittedError("OODTransform needs a fitted detector: call detector.fit(transitions) first")
        threshold = detector.threshold_ if threshold is None else float(threshold)
        if threshold is None:
            raise NotFittedError("the detector has no threshold: call detector.calibrate(validation, rule=...) "
                                 "or pass threshold=")
        # an unsupported backend fails here, not in a rollout
        detector.step_scorer(torch.Size([]), *(() if step_backend is None else (step_backend,)))
        keys = detector.keys
        self.attribution_key = attribution_key if detector.supports_attribution else None
        out_keys = [score_key, flag_key] + ([] if error_key is None else [error_key])
        out_keys += [] if self.attribution_key is None else [attribution_key]
        super().__init__(in_keys=[keys.observation, keys.action], out_keys=out_keys)
        self.detector = detector
        self.threshold = threshold
        self.score_key, self.flag_key, self.error_key, self.fail_safe = score_key, flag_key, error_key, fail_safe
        self.step_backend = step_backend
        # where s' sits inside the step's "next" tensordict, resolved once rather than on every step
        nxt = keys.next_observation
        self._obs_key, self._action_key = keys.observation, keys.action
        self._next_key = as_key(nxt[1:]) if isinstance(nxt, tuple) and nxt[0] == "next" else nxt
        self.errors: deque[str] = deque(maxlen=_KEPT_ERRORS)
        self.error_count = 0
        self._scorer: StepScorer | None = None  # built at reset (or at the first step without one)
        self._lean = False  # the next step may take the lean path (a scorer, no failed sub-envs; set at reset)
        self._batch, self._flag_shape, self._cpu, self._single = torch.Size(), (1,), True, True
        self._checks_inputs = False  # the scorer scores non-finite inputs itself (see OODDetector.step_scorer)
        self._scorer_attributes = False  # the scorer keeps the attribution of its last step (``last_attribution``)
        self._device = detector.device  # where the scorer wants its inputs (read at reset)
        self._online = _Online()  # the detector's state of the running episodes
        self._state_ready = False  # init_state succeeded since the last failure
        self._failed: torch.Tensor | None = None  # [*batch] sub-envs whose detector state could not be set up

    @property
    def threshold(self) -> float:
        return self._threshold

    @threshold.setter
    def threshold(self, value: float) -> None:
        if not math.isfinite(value):  # score > NaN or > inf is never True: not even NaN inputs would be flagged
            raise ValueError(f"the threshold must be finite, got {value}")
        self._threshold = float(value)
        # compared with the score on every step (a CPU 0-dim tensor also compares with scores on another device)
        self._threshold_tensor = torch.tensor(self._threshold)

    # ----------------------------------------------------------------------------------------- online
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        score, error = self._score_step(tensordict.get(self._obs_key), tensordict.get(self._action_key),
                                        next_tensordict.get(self._next_key))
        next_tensordict.set(self.score_key, score)
        next_tensordict.set(self.flag_key, torch.gt(score, self._threshold_tensor))
        if self.error_key is not None:
            next_tensordict.set(self.error_key, error)
        if self.attribution_key is not None:
            shares = self._attribution(score.shape[:-1])
            next_tensordict.set(self.attribution_key, shares if self._cpu else shares.to(score.device))
        return next_tensordict

    def _attribution(self, batch: torch.Size) -> torch.Tensor:
        """The attribution of the step just scored: the scorer's own (``last_attribution``: (state, shares) of its
        last step, computed with the score) when the state is its last one, else the detector's
        ``state_attribution`` (equal shares if the detector failed)."""
        if self._scorer_attributes:
            state, shares = self._scorer.last_attribution
            if state is self._online.state:
                return shares
        dim = self.detector.observation_dim_
        try:
            return self.detector.state_attribution(self._online.state).reshape(*batch, dim)
        except Exception as e:  # noqa: BLE001 - as for the score: a monitor must not crash the rollout
            self._fail(e)
            return torch.full((*batch, dim), 1.0 / dim)

    def _score_step(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor):
        """(score [*batch, 1] float32, failure mask [*batch, 1]) of one step, on the observation's device.

        The usual step (float32 inputs on the detector's device, finite, a valid score, every sub-env with a
        state) costs the scorer, one reduction of the score with one host sync and the outputs' allocations, plus
        one of the inputs with a host sync for a scorer that does not check them itself; every other case takes
        :meth:`_checked_step`."""
        lean = self._lean and obs.dtype is _F32 and action.dtype is _F32 and next_obs.dtype is _F32 \
            and (obs.is_cpu if self._cpu else obs.device == self._device)
        if lean and (self._checks_inputs or math.isfinite(torch.cat((obs, action, next_obs), -1).sum().item())):
            try:
                score, state = self._scorer(obs, action, next_obs, self._online.state)
            except Exception as e:  # noqa: BLE001 - a monitor inside a rollout must not crash the rollout
                return self._failed_step(e, obs)
            self._online.state = state
            if type(score) is torch.Tensor and score.dtype is _F32 and score.shape == self._batch:
                # NaN if any score is NaN (or -inf beside +inf), -inf if any is -inf
                total = score.item() if self._single else score.sum().item()
                same_device = score.is_cpu if self._cpu else score.device == obs.device
                if total == total and total != -math.inf and same_device:
                    return score.unsqueeze(-1), self._no_failure(obs.device)
            return self._validated(score, obs)
        return self._checked_step(obs, action, next_obs)

    def _no_failure(self, device: torch.device) -> torch.Tensor:
        """The all-False failure mask [*batch, 1] (on CPU numpy's zeros: a third of ``torch.zeros``'s cost)."""
        if self._cpu:
            return torch.from_numpy(np.zeros(self._flag_shape, np.bool_))
        return torch.zeros(self._flag_shape, dtype=torch.bool, device=device)

    def _checked_step(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor):
        """:meth:`_score_step` for any inputs: cast, moved, non-finite ones scored by ``score_step`` (+inf)."""
        try:
            if self._scorer is None:
                self._build_scorer(obs.shape[:-1])
            inputs = tuple(t.to(self._device, _F32) for t in (obs, action, next_obs))
            if self._checks_inputs or math.isfinite(torch.cat(inputs, -1).sum().item()):
                score, state = self._scorer(*inputs, self._online.state)
            else:  # the checked path: +inf for the transitions with NaN/Inf in s, a or s'
                score, state = self.detector.score_step(*inputs, self._online.state)
            self._online.state = state
        except Exception as e:  # noqa: BLE001 - see _score_step
            return self._failed_step(e, obs)
        return self._validated(score, obs)

    def _failed_step(self, error: Exception, obs: torch.Tensor):
        """Record ``error``: the step scores +inf and is marked failed."""
        self._fail(error)
        batch = obs.shape[:-1]
        return (torch.full((*batch, 1), math.inf, device=obs.device),
                torch.ones(*batch, 1, dtype=torch.bool, device=obs.device))

    def _validated(self, score, obs: torch.Tensor):
        """(score [*batch, 1], failure mask [*batch, 1]) of a scorer's output: the checks of :meth:`_checked` and
        the sub-envs without a detector state."""
        batch = obs.shape[:-1]
        try:
            score, failed = self._checked(score, batch, obs.device)
        except Exception as e:  # noqa: BLE001 - see _score_step
            return self._failed_step(e, obs)
        if self._failed is not None:
            self._fail(RuntimeError(f"no detector state for {int(self._failed.sum())} sub-env(s) since "
                                    f"{self.errors[-1] if self.errors else 'a failed reset'}"))
            failed = self._failed.to(obs.device) if failed is None else failed | self._failed.to(obs.device)
            score = score.masked_fill(failed, math.inf)
        if failed is None:
            return score.unsqueeze(-1), torch.zeros(*batch, 1, dtype=torch.bool, device=obs.device)
        return score.unsqueeze(-1), failed.unsqueeze(-1)

    def _checked(self, score, batch: torch.Size, device: torch.device):
        """``score`` as float32 [*batch] on ``device`` and the mask of NaN/-inf scores (None when there are none,
        found by one reduction); raises on a wrong shape or a non-floating dtype."""
        if not isinstance(score, torch.Tensor) or score.shape != batch:
            shape = list(score.shape) if isinstance(score, torch.Tensor) else type(score).__name__
            raise ValueError(f"the detector returned scores of shape {shape} for a batch of shape {list(batch)}")
        if score.dtype is not _F32:
            if not score.dtype.is_floating_point:
                raise TypeError(f"the detector returned {score.dtype} scores; scores must be floating point")
            score = score.float()
        if score.device != device:
            score = score.to(device)
        total = score.sum().item()  # NaN if any score is NaN (or -inf beside +inf), -inf if any is -inf
        if total == total and total != -math.inf:
            return score, None
        invalid = torch.isnan(score) | torch.isneginf(score)
        self._fail(ValueError(f"the detector returned NaN or -inf for {int(invalid.sum())} of {invalid.numel()} "
                              "sub-env(s)"))
        return score.masked_fill(invalid, math.inf), invalid

    def _fail(self, error: Exception) -> None:
        """Record a detector failure (or raise it when not ``fail_safe``)."""
        if not self.fail_safe:
            raise error
        if not self.error_count:
            warnings.warn(f"OODTransform: detector failure {error!r}; flagging the step (fail-safe)")
        self.error_count += 1
        self.errors.append(repr(error))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        device = tensordict_reset.device
        entries = {self.score_key: torch.zeros(*batch, 1, device=device),
                   self.flag_key: torch.zeros(*batch, 1, dtype=torch.bool, device=device)}
        if self.error_key is not None:
            entries[self.error_key] = torch.zeros(*batch, 1, dtype=torch.bool, device=device)
        if self.attribution_key is not None:
            entries[self.attribution_key] = torch.zeros(*batch, self.detector.observation_dim_, device=device)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None and self.score_key in tensordict.keys():
            mask = mask.reshape(*batch, 1)
            entries = {key: torch.where(mask, value, tensordict.get(key, value)) for key, value in entries.items()}
        self._reset_detector(batch, None if mask is None else mask.reshape(batch))
        for key, value in entries.items():
            tensordict_reset.set(key, value)
        return tensordict_reset

    def _build_scorer(self, batch: torch.Size) -> None:
        """The detector's step scorer for ``batch`` sub-envs, and what the lean step of :meth:`_score_step` needs."""
        backend = () if self.step_backend is None else (self.step_backend,)
        self._scorer, self._device = self.detector.step_scorer(batch, *backend), self.detector.device
        self._batch, self._flag_shape, self._cpu = torch.Size(batch), (*batch, 1), self._device.type == "cpu"
        self._single = self._batch.numel() == 1
        self._checks_inputs = getattr(self._scorer, "checks_inputs", False)  # scores NaN/inf inputs as score_step
        self._scorer_attributes = self.attribution_key is not None and hasattr(self._scorer, "last_attribution")

    def _reset_detector(self, batch: torch.Size, mask: torch.Tensor | None) -> None:
        """Build the step scorer and (re)set the detector's state of the sub-envs in ``mask`` (all if None)."""
        self._lean = False
        try:
            self._build_scorer(batch)
            if mask is None or not self._state_ready:
                self._online.state = self.detector.init_state(batch)
            else:
                self._online.state = self.detector.reset_state(self._online.state, mask)
        except Exception as e:  # noqa: BLE001 - see _score_step
            self._fail(e)
            self._online.state, self._state_ready = None, False
            self._failed = torch.ones(batch, dtype=torch.bool)
            return
        self._state_ready = True
        if self._failed is not None:  # the sub-envs reset now have a valid state again
            self._failed = None if mask is None else self._failed & ~mask.cpu()
            if self._failed is not None and not self._failed.any():
                self._failed = None
        self._lean = self._failed is None

    # ----------------------------------------------------------------------------------------- offline
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Score a stored rollout or a replay-buffer sample: writes ``("next", score_key)`` and ``flag_key``."""
        score = self.detector.score(tensordict).unsqueeze(-1)
        tensordict.set(("next", self.score_key), score)
        tensordict.set(("next", self.flag_key), score > self.threshold)
        if self.attribution_key is not None:
            tensordict.set(("next", self.attribution_key), self.detector.attribute(tensordict))
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # the transform only reads; nothing to invert

    # ----------------------------------------------------------------------------------------- specs
    def set_container(self, container) -> None:
        """Attach to an env (or a Compose) and check at once that the env has the detector's keys and dims."""
        super().set_container(container)
        if isinstance(container, Compose) and any(getattr(t, "is_perturbation", False) for t in container.transforms):
            warnings.warn("OODTransform shares a Compose with a perturbation transform: every transform of a Compose "
                          "sees the inverse-transformed input, so the detector would judge the perturbed action. "
                          "Nest instead: TransformedEnv(TransformedEnv(base, perturbation), OODTransform(detector), "
                          "auto_unwrap=False), as make_env(task, scenario) does", UserWarning, stacklevel=2)
        parent = self.parent
        if parent is not None:
            self._check_entries(parent.full_observation_spec, parent.full_action_spec)

    def _check_entries(self, observation_spec: Composite | None, action_spec: Composite | None) -> None:
        """Raise ``ValueError`` naming the key when the env lacks an entry the detector reads or its dim differs."""
        keys = self.detector.keys
        checks = []
        if observation_spec is not None:
            checks += [("observation", keys.observation, observation_spec, self.detector.observation_dim_),
                       ("next-observation", self._next_key, observation_spec, self.detector.observation_dim_)]
        if action_spec is not None:
            checks.append(("action", keys.action, action_spec, self.detector.action_dim_))
        for role, key, spec, dim in checks:
            if key not in spec.keys(True):
                raise ValueError(f"OODTransform: the env has no {role} entry {key!r} for the detector; "
                                 f"its keys: {sorted(map(str, spec.keys(True, True)))}")
            shape = spec[key].shape
            if len(shape) == 0 or shape[-1] != dim:
                raise ValueError(f"OODTransform: {type(self.detector).__name__} was fitted on {role} dim {dim}, "
                                 f"but the env's {role} entry {key!r} has shape {list(shape)}")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._check_entries(observation_spec, None)
        shape = (*observation_spec.shape, 1)
        device = observation_spec.device
        observation_spec[self.score_key] = Unbounded(shape=shape, dtype=torch.float32, device=device)
        if self.attribution_key is not None:
            observation_spec[self.attribution_key] = Unbounded(
                shape=(*observation_spec.shape, self.detector.observation_dim_), dtype=torch.float32, device=device)
        for key in [k for k in self.out_keys[1:] if k != self.attribution_key]:
            observation_spec[key] = Categorical(2, shape=shape, dtype=torch.bool, device=device)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        self._check_entries(None, input_spec["full_action_spec"])
        return input_spec
