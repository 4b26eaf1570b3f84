"""The floor rows of ``bench-detector``: a TorchRL transform that writes what ``OODTransform`` writes, without a
detector (:class:`FloorTransform`), so that a detector's added cost per step is read beside what any transform
writing the same entries, or reading the same weights, adds.

Example:
    >>> from torchrl_ood.apps.floor_transform import FloorTransform
    >>> from torchrl_ood.envs import make_env
    >>> make_env("halfcheetah", seed=0).append_transform(FloorTransform()).rollout(2)["next", "floor"].shape
    torch.Size([2, 1])
"""
from __future__ import annotations

import numpy as np
import torch
from torchrl.data import Categorical, Unbounded
from torchrl.envs import Transform

__all__ = ["FloorTransform"]


class FloorTransform(Transform):
    """TorchRL's per-step floor: a transform whose ``_step`` writes the entries ``keys``, each from one tensor
    operation and nothing else: the first a float32 slice of the observation, the others bool comparisons of it
    (``("floor", "flag", "error")``: the entries ``OODTransform`` writes, without a detector), then the entries
    ``vector_keys``, each a float32 copy of the whole observation (the shape of ``ood_attribution``). With
    ``weights`` (a float array, e.g. a model's parameters) each step also reads every element once (its maximum,
    one SIMD pass): the least a scorer that multiplies every weight per step pays for bringing them to the core.

    Example:
        >>> import numpy as np
        >>> from torchrl_ood.apps.floor_transform import FloorTransform
        >>> from torchrl_ood.envs import make_env
        >>> floor = FloorTransform(("floor", "flag"), ("shares",), weights=np.ones(1000, np.float32))
        >>> td = make_env("halfcheetah", seed=0).append_transform(floor).rollout(2)
        >>> td["next", "floor"].shape, td["next", "flag"].dtype, td["next", "shares"].shape, floor.weights_read
        (torch.Size([2, 1]), torch.bool, torch.Size([2, 17]), 1.0)
    """

    def __init__(self, keys=("floor",), vector_keys=(), weights: np.ndarray | None = None):
        super().__init__(in_keys=["observation"], out_keys=[*keys, *vector_keys])
        self.flag_keys, self.vector_keys, self.weights = list(keys[1:]), list(vector_keys), weights
        self.weights_read = None

    def _write(self, tensordict):
        observation = tensordict.get("observation")
        value = observation[..., :1]
        tensordict.set(self.out_keys[0], value)
        for key in self.flag_keys:
            tensordict.set(key, value > 0)
        for key in self.vector_keys:
            tensordict.set(key, observation.clone())
        if self.weights is not None:
            self.weights_read = float(self.weights.max())
        return tensordict

    def _step(self, tensordict, next_tensordict):
        return self._write(next_tensordict)

    def _reset(self, tensordict, tensordict_reset):
        return self._write(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        spec = observation_spec["observation"]
        shape = (*spec.shape[:-1], 1)
        observation_spec[self.out_keys[0]] = Unbounded(shape=shape, dtype=spec.dtype, device=spec.device)
        for key in self.flag_keys:
            observation_spec[key] = Categorical(2, shape=shape, dtype=torch.bool, device=spec.device)
        for key in self.vector_keys:
            observation_spec[key] = Unbounded(shape=spec.shape, dtype=spec.dtype, device=spec.device)
        return observation_spec
