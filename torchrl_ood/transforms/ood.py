"""``OODTransform``: score every transition of a TorchRL env and flag the out-of-distribution ones.

On each step the transform reads the root ``"observation"`` (s_t), the root ``"action"`` (a_t) and the next
``"observation"`` (s_{t+1}), asks its detector for a score and writes ``("next", "ood_score")`` (float32
[*batch, 1]) and ``("next", "ood_flag")`` (bool [*batch, 1], score > threshold). A detector that attributes its
score to observation dimensions (``detector.supports_attribution``, e.g. :class:`ResidualDetector`) also gets
``("next", "ood_attribution")`` (float32 [*batch, observation_dim], each dimension's share); only then is the
entry declared in the spec. ``step_mdp`` moves both to the
root, where a fallback policy reads the flag at t+1. Reset writes the neutral values 0 / False (only for the
sub-envs being reset, in a partial reset) and resets the detector's per-sub-env state.

Composition. Put the transform *outermost*: after any observation transform (or s_t and s_{t+1} disagree), and
*above* any action perturbation, nested rather than in the same ``Compose`` (every transform of a Compose sees
the perturbed action)::

    env = TransformedEnv(TransformedEnv(base, ActionOffset(...)), OODTransform(detector), auto_unwrap=False)

so the detector scores the policy's own action, as the paper prescribes.

Safety inside a rollout: a transition with NaN/Inf in s, a or s' scores ``+inf`` and is flagged. With
``fail_safe=True`` (default) an exception raised by the detector is not propagated: the step scores ``+inf``, is
flagged, the error is kept in ``errors`` (the most recent 100; ``error_count`` counts all of them, so a detector
failing on every step of a long run costs no memory) and warned about once; ``fail_safe=False`` re-raises.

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

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Transform

from torchrl_ood.data import as_key
from torchrl_ood.detectors.base import NotFittedError, OODDetector

_KEPT_ERRORS = 100  # detector errors kept in OODTransform.errors (the most recent ones)


class OODTransform(Transform):
    """Writes ``ood_score`` and ``ood_flag`` for every step (see the module docstring).

    Args:
        detector: a fitted :class:`~torchrl_ood.detectors.base.OODDetector` (PEDM or a baseline).
        threshold: flag threshold; defaults to the detector's calibrated ``threshold_``.
        score_key, flag_key: names of the written entries (under ``"next"`` after a step).
        attribution_key: name of the attribution entry, written only for detectors that support it.
        fail_safe: on a detector exception inside a rollout, flag the step instead of raising.

    Example:
        >>> from torchrl.envs import GymEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_ood import PEDM, OODTransform
        >>> env = GymEnv("InvertedPendulum-v5")
        >>> data = env.rollout(50, break_when_any_done=False).unsqueeze(0).expand(2, -1).clone()
        >>> detector = PEDM.fit(data, hidden=(8,), max_epochs=1, progress=False).calibrate(data)
        >>> env = env.append_transform(OODTransform(detector, threshold=1e6))
        >>> check_env_specs(env)  # ood_score / ood_flag are declared in the observation spec
        >>> bool(env.rollout(3, break_when_any_done=False)["next", "ood_flag"].any())
        False
    """

    def __init__(self, detector: OODDetector, threshold: float | None = None, score_key: str = "ood_score",
                 flag_key: str = "ood_flag", fail_safe: bool = True, attribution_key: str = "ood_attribution"):
        if not isinstance(detector, OODDetector):
            raise TypeError(f"detector must be an OODDetector (PEDM or a baseline), got {type(detector).__name__}")
        if not detector.is_fitted:
            raise NotFittedError("OODTransform needs a fitted detector: call detector.fit(transitions) first")
        threshold = detector.threshold_ if threshold is None else float(threshold)
        if threshold is None:
            raise NotFittedError("the detector has no threshold: call detector.calibrate(validation, rule=...) "
                                 "or pass threshold=")
        if not math.isfinite(threshold):  # score > NaN or > inf is never True: not even NaN inputs would be flagged
            raise ValueError(f"the threshold must be finite, got {threshold}")
        keys = detector.keys
        self.attribution_key = attribution_key if detector.supports_attribution else None
        out_keys = [score_key, flag_key] + ([attribution_key] if self.attribution_key else [])
        super().__init__(in_keys=[keys.observation, keys.action], out_keys=out_keys)
        self.detector = detector
        self.threshold = threshold
        self.score_key, self.flag_key, self.fail_safe = score_key, flag_key, fail_safe
        # where s' sits inside the step's "next" tensordict, resolved once rather than on every step
        nxt = keys.next_observation
        self._next_key = as_key(nxt[1:]) if isinstance(nxt, tuple) and nxt[0] == "next" else nxt
        self.errors: deque[str] = deque(maxlen=_KEPT_ERRORS)
        self.error_count = 0
        self._state = None

    # ----------------------------------------------------------------------------------------- online
    def _score_step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> torch.Tensor:
        keys = self.detector.keys
        obs, action = tensordict.get(keys.observation), tensordict.get(keys.action)
        next_obs = next_tensordict.get(self._next_key)
        try:
            score, self._state = self.detector.score_step(obs, action, next_obs, self._state)
        except Exception as e:  # noqa: BLE001 - a monitor inside a rollout must not crash the rollout
            if not self.fail_safe:
                raise
            if not self.error_count:
                warnings.warn(f"OODTransform: the detector raised {e!r}; flagging the step (fail-safe)")
            self.error_count += 1
            self.errors.append(repr(e))
            score = torch.full(obs.shape[:-1], float("inf"))
        return score.to(next_obs.device)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        score = self._score_step(tensordict, next_tensordict).unsqueeze(-1)
        next_tensordict.set(self.score_key, score)
        next_tensordict.set(self.flag_key, score > self.threshold)
        if self.attribution_key is not None:
            next_tensordict.set(self.attribution_key, self._attribution(score.shape[:-1]).to(score.device))
        return next_tensordict

    def _attribution(self, batch: torch.Size) -> torch.Tensor:
        """The detector's attribution of the step just scored (equal shares if the detector failed)."""
        dim = self.detector.observation_dim_
        try:
            return self.detector.state_attribution(self._state).reshape(*batch, dim)
        except Exception as e:  # noqa: BLE001 - as for the score: a monitor must not crash the rollout
            if not self.fail_safe:
                raise
            self.error_count += 1
            self.errors.append(repr(e))
            return torch.full((*batch, dim), 1.0 / dim)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        device = tensordict_reset.device
        score = torch.zeros(*batch, 1, device=device)
        flag = torch.zeros(*batch, 1, dtype=torch.bool, device=device)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None and self.score_key in tensordict.keys():
            mask = mask.reshape(*batch, 1)
            score = torch.where(mask, score, tensordict.get(self.score_key))
            flag = torch.where(mask, flag, tensordict.get(self.flag_key))
        if self._state is None or mask is None:
            self._state = self.detector.init_state(batch)
        else:
            self._state = self.detector.reset_state(self._state, mask.reshape(batch))
        tensordict_reset.set(self.score_key, score)
        tensordict_reset.set(self.flag_key, flag)
        if self.attribution_key is not None:
            attribution = torch.zeros(*batch, self.detector.observation_dim_, device=device)
            if mask is not None and self.attribution_key in tensordict.keys():
                attribution = torch.where(mask, attribution, tensordict.get(self.attribution_key))
            tensordict_reset.set(self.attribution_key, attribution)
        return tensordict_reset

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
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs_key = self.detector.keys.observation
        if obs_key not in observation_spec.keys(True):
            raise ValueError(f"OODTransform: the env has no observation entry {obs_key!r} for the detector; "
                             f"observation keys: {sorted(map(str, observation_spec.keys(True, True)))}")
        self.detector.check_compatible(observation_shape=observation_spec[obs_key].shape)
        shape = (*observation_spec.shape, 1)
        device = observation_spec.device
        observation_spec[self.score_key] = Unbounded(shape=shape, dtype=torch.float32, device=device)
        observation_spec[self.flag_key] = Categorical(2, shape=shape, dtype=torch.bool, device=device)
        if self.attribution_key is not None:
            observation_spec[self.attribution_key] = Unbounded(
                shape=(*observation_spec.shape, self.detector.observation_dim_), dtype=torch.float32, device=device)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        action_key = self.detector.keys.action
        action_spec = input_spec["full_action_spec"]
        if action_key not in action_spec.keys(True):
            raise ValueError(f"OODTransform: the env has no action entry {action_key!r}; action keys: "
                             f"{sorted(map(str, action_spec.keys(True, True)))}")
        self.detector.check_compatible(action_shape=action_spec[action_key].shape)
        return input_spec
