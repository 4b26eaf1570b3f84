"""What the detectors that wrap a fitted base detector share: the base given as a detector or as its spec, and the
base's part of a checkpoint.

:class:`~torchrl_ood.detectors.sequential.SequentialDetector` and
:class:`~torchrl_ood.detectors.residual.ResidualDetector` (and DEXTERCusum through the first) hold a fitted
``base``. In a checkpoint the base is described in the header by :func:`base_spec` (class, parameters, dims,
threshold) and its tensors are stored under ``"base."``; :func:`base_from_spec` rebuilds it, and
:class:`BaseWrapper` writes and reads its tensors.

Example:
    >>> from torchrl_ood import PEDM
    >>> spec = base_spec(PEDM(members=2))
    >>> spec["class"], spec["params"]["members"]
    ('PEDM', 2)
    >>> base, dims = base_from_spec(spec)
    >>> type(base).__name__, dims
    ('PEDM', None)
"""
from __future__ import annotations

import torch

from torchrl_ood.detectors.base import OODDetector, check_threshold

__all__ = ["BaseWrapper", "base_from_spec", "base_spec", "resolve_base"]

_BASE_PREFIX = "base."


def base_spec(base: OODDetector) -> dict:
    """A wrapped base detector as JSON-friendly metadata (class, parameters, dims, threshold), for checkpoints."""
    return {"class": type(base).__name__, "params": base.get_params(), "observation_dim": base.observation_dim_,
            "action_dim": base.action_dim_, "threshold": base.threshold_, "calibration": base.calibration_}


def base_from_spec(spec: dict) -> tuple[OODDetector, tuple[int, int] | None]:
    """The (unweighted) base detector described by ``spec`` and its fitted dims, restored by ``_load_state_tensors``."""
    try:
        klass = OODDetector._registry[spec["class"]]
        base = klass(**spec["params"])
    except KeyError as e:
        raise ValueError(f"base spec lacks {e} or names an unknown detector class; known: "
                         f"{sorted(OODDetector._registry)}") from None
    base.threshold_, base.calibration_ = check_threshold(spec.get("threshold")), spec.get("calibration")
    dims = spec.get("observation_dim"), spec.get("action_dim")
    return base, (None if None in dims else (int(dims[0]), int(dims[1])))


def resolve_base(base: OODDetector | dict, kind: type[OODDetector],
                 requirement: str) -> tuple[OODDetector, tuple[int, int] | None]:
    """``base`` as a detector of type ``kind`` (a spec dict is rebuilt) and its pending dims (``None`` for a detector);
    ``TypeError`` saying ``base must be <requirement>`` otherwise."""
    pending_dims = None
    if isinstance(base, dict):
        base, pending_dims = base_from_spec(base)
    if not isinstance(base, kind):
        raise TypeError(f"base must be {requirement}, got {type(base).__name__}")
    return base, pending_dims


class BaseWrapper:
    """Mixin of the detectors that wrap a ``base``: the base's tensors in a checkpoint, under ``"base."``.

    A wrapper built from a spec holds the base's fitted dims in ``_pending_base_dims`` until its tensors load.

    Example:
        >>> from torchrl_ood import SequentialDetector
        >>> issubclass(SequentialDetector, BaseWrapper)
        True
    """

    base: OODDetector
    _pending_base_dims: tuple[int, int] | None

    def _base_state_tensors(self) -> dict[str, torch.Tensor]:
        """The base's tensors, named ``base.<name>``."""
        return {f"{_BASE_PREFIX}{name}": t for name, t in self.base._state_tensors().items()}

    def _restore_base_dims(self) -> None:
        """Give a base rebuilt from its spec the fitted dims the spec recorded (before its tensors load)."""
        if self._pending_base_dims is not None:
            self.base.observation_dim_, self.base.action_dim_ = self._pending_base_dims
        self._pending_base_dims = None

    def _load_base_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        """Load the base's tensors from a wrapper's checkpoint tensors (the ``base.`` ones)."""
        self.base._load_state_tensors({k[len(_BASE_PREFIX):]: v for k, v in tensors.items()
                                       if k.startswith(_BASE_PREFIX)})
