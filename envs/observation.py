"""One float32 ``"observation"`` vector from an env's observation entries (dm-control's ``position``, ``velocity``...).

Detectors and the suite's policies read one observation vector. dm-control tasks expose several float64 entries
and float64 actions. :func:`observation_vector` returns the one ``Compose`` that concatenates the entries and
casts observations and actions to float32. Keep it as one ``Compose``, appended directly to the base env: split
into nested layers, the outer ``DoubleToFloat`` changes the action spec under an inner layer's ``rand_action``,
and ``rand_action``, ``check_env_specs`` and random-policy rollouts fail with a long TorchRL ``RuntimeError``.

Example:
    >>> from torchrl.envs import DMControlEnv, TransformedEnv
    >>> from torchrl.envs.utils import check_env_specs
    >>> from torchrl_ood.envs import observation_vector
    >>> base = DMControlEnv("cartpole", "balance")
    >>> env = TransformedEnv(base, observation_vector(base))
    >>> check_env_specs(env)
    >>> env.rollout(3)["next", "observation"].shape, env.action_spec.dtype
    (torch.Size([3, 5]), torch.float32)
"""
from __future__ import annotations

from typing import Sequence

from tensordict.utils import NestedKey
from torchrl.envs import CatTensors, Compose, DoubleToFloat, EnvBase

__all__ = ["observation_vector"]


def observation_vector(env: EnvBase, out_key: NestedKey = "observation",
                       exclude: Sequence[NestedKey] = ("pixels",)) -> Compose:
    """``Compose(CatTensors(<env's observation entries> -> out_key), DoubleToFloat())`` for ``env``.

    Args:
        env: the env whose observation entries are concatenated (a ``DMControlEnv``, or any env whose
            observation spec holds several vector entries; read before any transform is appended).
        out_key: the entry written (``"observation"``: what detectors, policies and perturbations read).
        exclude: entries left out (images: ``"pixels"``).

    Raises:
        ValueError: the env has no observation entry left to concatenate.
    """
    keys = [k for k in env.observation_spec.keys(True, True) if k not in exclude]
    if not keys:
        raise ValueError(f"{type(env).__name__} has no observation entry to concatenate (excluded: {list(exclude)})")
    return Compose(CatTensors(in_keys=keys, out_key=out_key), DoubleToFloat())
