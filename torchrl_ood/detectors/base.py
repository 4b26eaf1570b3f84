"""The contract every detector shares: fit, score, calibrate, predict, save / load, and online stepping.

Detectors follow scikit-learn's conventions: constructor arguments are stored under their own names
(``get_params``), fitted attributes end in ``_`` (``threshold_``, ``observation_dim_``). A subclass implements
``_fit(train, validation)`` and ``_score(transitions)``; sequence models also override the online hooks
``init_state`` / ``score_step`` / ``reset_state`` so that ``OODTransform`` can carry their per-sub-env state.

Non-finite inputs never reach a subclass: their transitions get the score ``+inf`` (and so the flag True), as do
NaN and ``-inf`` scores. ``step_scorer`` gives the online path without the per-call checks (``OODTransform`` does
them once, when attached and at reset).

Online and offline scores agree within :data:`SCORE_TOLERANCE`, not bit for bit: a transition scored alone inside
a rollout (``score_step``, one row) and the same transition scored with its episode (``score``, many rows) run
through different float32 matrix kernels that sum in different orders. Flags can therefore differ only for a
transition whose score lies within that tolerance of the threshold.

Example:
    >>> from torchrl_ood import PEDM
    >>> PEDM.fit  # doctest: +ELLIPSIS
    <function ...>
"""
from __future__ import annotations

import difflib
import functools
import inspect
import itertools
import math
import os
from typing import Any, Callable, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_ood.checkpoint import CheckpointError, load_tensors, save_tensors
from torchrl_ood.data import TransitionKeys, Transitions, as_key, read_fit_transitions, read_transitions
from torchrl_ood.thresholds import compute_threshold


#: ``step(observation, action, next_observation, state) -> (scores [*batch], state)``: one env step's scores.
StepScorer = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, Any], tuple[torch.Tensor, Any]]

#: How far a detector's online score (``OODTransform`` in a rollout) may lie from its offline score of the same
#: transition (``detector.score`` on the stored rollout), for every detector of the package, as ``torch.isclose``
#: arguments: ``|online - offline| <= atol + rtol * |offline|``. Why not zero: float32 rounding. Online, each step
#: is a one-row matrix product; offline, the rows of a whole rollout go through one batched product, whose kernel
#: sums in another order, so every layer can differ by a few units in the last place (float32 eps: 1.2e-7).
#: Measured on 1000-step HalfCheetah-v5 rollouts and 200-step InvertedPendulum-v5 ones (1 thread, CPU): PEDM at
#: most 5.4e-7 absolute, LSTM / LSTM+ 4.8e-7, RIQN 1.2e-7, a SequentialDetector's CUSUM statistic, which sums the
#: per-step differences over an episode, 1.9e-5 at values up to 60 (relative 3e-7); the scikit-learn baselines
#: (float64) are bit-identical. The monitor (``ResidualDetector``) computes its features in float64: in float32 their
#: cancellations (the action effect m(s, a) - m(s, 0), projections on small directions) amplified the kernels'
#: rounding to 3.7e-4 at a score of 2.93 under a noisy policy; in float64 online and offline agree to float32
#: rounding of the score (bit-identical on the pendulum rollouts of tests/test_monitor_faults.py). Effect on flags: a step whose score is within ``atol + rtol * |threshold|`` of the
#: threshold may be flagged online and not offline, or the reverse; every other step gets the same flag.
SCORE_TOLERANCE: dict[str, float] = {"rtol": 1e-5, "atol": 1e-5}


@functools.lru_cache(maxsize=16)
def sub_env_index(n: int) -> torch.Tensor:
    """``arange(n)``, the ``episode`` of one step of n sub-envs, built once per n (online scoring is per step)."""
    return torch.arange(n)


def check_threshold(value: Any) -> float | None:
    """``value`` as a threshold: ``None`` (not calibrated) or a finite number; ``ValueError`` otherwise.

    Example:
        >>> check_threshold(0.5), check_threshold(None)
        (0.5, None)
    """
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"a threshold must be None or a finite number, got {value!r}")
    return float(value)


class NotFittedError(RuntimeError):
    """A detector used before ``fit`` (or before ``calibrate`` where a threshold is needed).

    Example:
        >>> from torchrl_ood import NotFittedError, PEDM
        >>> try:
        ...     PEDM().score(None)
        ... except NotFittedError as e:
        ...     print(type(e).__name__)
        NotFittedError
    """


def _init_parameters(cls) -> list[inspect.Parameter]:
    """Named constructor parameters of ``cls`` and of the detector bases its ``**kwargs`` are passed on to."""
    found: dict[str, inspect.Parameter] = {}
    for klass in cls.__mro__:
        if not (isinstance(klass, type) and issubclass(klass, OODDetector)):
            continue
        params = inspect.signature(klass.__init__).parameters
        for name, p in params.items():
            if name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
                found.setdefault(name, p.replace(kind=p.KEYWORD_ONLY))
        if not any(v.kind == v.VAR_KEYWORD for v in params.values()):
            break
    return list(found.values())


def init_param_names(cls) -> list[str]:
    """Names of the constructor parameters of detector class ``cls`` (with those its ``**kwargs`` pass on).

    Example:
        >>> from torchrl_ood import SequentialDetector
        >>> init_param_names(SequentialDetector)[:3]
        ['base', 'statistic', 'drift']
    """
    return [p.name for p in _init_parameters(cls)]


def check_options(cls, given, allowed: list[str], known: list[str], note: str = "") -> None:
    """Raise ``TypeError`` naming the first option of ``given`` not in ``allowed`` and the closest ``known`` one.

    Example:
        >>> check_options(OODDetector, {"member": 3}, ["members"], ["members"])
        Traceback (most recent call last):
        ...
        TypeError: OODDetector.fit() got an unexpected keyword argument 'member'; did you mean 'members'? (valid: members)
    """
    bad = [k for k in given if k not in allowed]
    if bad:
        close = [] if bad[0] in known else difflib.get_close_matches(bad[0], known, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise TypeError(f"{cls.__name__}.fit() got an unexpected keyword argument {bad[0]!r}{hint} "
                        f"(valid: {', '.join(allowed)}){note}")


class _FitMethod:
    """``Detector.fit(data, **kw)`` builds a detector from the constructor's share of ``kw`` and fits it;
    ``detector.fit(data, **kw)`` fits that instance. Both return the fitted detector.

    The class form's signature (``help(PEDM.fit)``, ``inspect.signature``) lists the constructor options as
    keyword-only parameters, and a misspelt option is reported against that class with the closest valid name.
    """

    def __init__(self, func):
        self.func = func
        functools.update_wrapper(self, func)
        self.fit_params = list(inspect.signature(func).parameters)[2:]  # after (self, transitions)

    def __get__(self, instance, owner):
        func, fit_params = self.func, self.fit_params
        if instance is not None:
            cls = type(instance)

            @functools.wraps(func)
            def fit_instance(transitions, *args, **kwargs):
                check_options(cls, kwargs, fit_params, fit_params + init_param_names(cls),
                               f"; constructor options go to {cls.__name__}(...) or {cls.__name__}.fit(data, ...)")
                return func(instance, transitions, *args, **kwargs)

            fit_instance.__signature__ = inspect.signature(functools.partial(func, instance))
            return fit_instance

        init_params = _init_parameters(owner)
        names = [p.name for p in init_params]

        @functools.wraps(func)
        def build_and_fit(transitions, *args, **kwargs):
            check_options(owner, kwargs, fit_params + names, fit_params + names)
            init_kwargs = {k: kwargs.pop(k) for k in list(kwargs) if k in names}
            return func(owner(**init_kwargs), transitions, *args, **kwargs)

        fit_sig = list(inspect.signature(func).parameters.values())[1:]
        build_and_fit.__signature__ = inspect.Signature(fit_sig + [p for p in init_params if p.name not in fit_params])
        build_and_fit.__qualname__ = f"{owner.__name__}.fit"
        build_and_fit.__doc__ = (f"{inspect.cleandoc(func.__doc__)}\n\n{owner.__name__}.fit(transitions, **options) builds "
                                 f"{owner.__name__}(**options) and fits it: the keyword-only parameters above are "
                                 f"the constructor's (see help({owner.__name__})).")
        return build_and_fit


class OODDetector(TensorDictModuleBase):
    """Base class of all detectors (see the module docstring).

    Args:
        observation_key, action_key, next_observation_key: where transitions hold s, a, s'.
        score_key: where ``forward`` writes the score (default ``("next", "ood_score")``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ood import OODDetector
        >>> from torchrl_ood.detectors.classical import KNNDetector
        >>> obs = torch.randn(2, 30, 3)
        >>> td = TensorDict({"observation": obs, "action": torch.zeros(2, 30, 1), "next": {"observation": obs}}, [2, 30])
        >>> detector = KNNDetector.fit(td).calibrate(td, rule="max")
        >>> isinstance(detector, OODDetector), detector.predict(td).any().item()
        (True, False)
    """

    _registry: ClassVar[dict[str, type["OODDetector"]]] = {}
    #: True for detectors whose score depends on the episode's history (they need time-ordered episodes).
    sequential: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        OODDetector._registry[cls.__name__] = cls

    def __init__(
        self,
        observation_key="observation",
        action_key="action",
        next_observation_key=("next", "observation"),
        score_key=("next", "ood_score"),
    ):
        super().__init__()
        self.observation_key = as_key(observation_key)
        self.action_key = as_key(action_key)
        self.next_observation_key = as_key(next_observation_key)
        self.score_key = as_key(score_key)
        self.keys = TransitionKeys(self.observation_key, self.action_key, self.next_observation_key)
        self.in_keys = [self.observation_key, self.action_key, self.next_observation_key]
        self.out_keys = [self.score_key]
        self.threshold_: float | None = None
        self.calibration_: dict | None = None
        self.observation_dim_: int | None = None
        self.action_dim_: int | None = None

    # ----------------------------------------------------------------------------------------- parameters
    def get_params(self) -> dict[str, Any]:
        """Constructor arguments of this detector (scikit-learn convention), JSON-friendly."""
        return {name: getattr(self, name) for name in init_param_names(type(self))}

    @property
    def is_fitted(self) -> bool:
        return self.observation_dim_ is not None

    def _require_fitted(self):
        if not self.is_fitted:
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet: call fit(transitions) first")

    # ----------------------------------------------------------------------------------------- fitting
    @_FitMethod
    def fit(self, transitions: TensorDictBase, validation: TensorDictBase | None = None):
        """Fit on nominal ``transitions`` (optionally an explicit ``validation`` set for model selection).

        Returns the fitted detector. Raises ``ValueError`` on empty or non-finite data.
        """
        train = read_fit_transitions(transitions, self.keys, "transitions")
        val = None if validation is None else read_fit_transitions(validation, self.keys, "validation")
        if val is not None and val.observation.shape[1:] != train.observation.shape[1:]:
            raise ValueError("validation and training transitions have different observation dimensions")
        self.observation_dim_ = train.observation.shape[-1]
        self.action_dim_ = train.action.shape[-1]
        try:
            self._fit(train, val)
        except BaseException:
            self.observation_dim_ = self.action_dim_ = None
            raise
        return self


    def _fit(self, train: Transitions, validation: Transitions | None) -> None:
        raise NotImplementedError

    # ----------------------------------------------------------------------------------------- scoring
    def _score(self, data: Transitions) -> torch.Tensor:
        """Scores [N] of finite transitions; subclasses implement this."""
        raise NotImplementedError

    def _check_dims(self, data: Transitions):
        got = (data.observation.shape[-1], data.action.shape[-1])
        if got != (self.observation_dim_, self.action_dim_):
            raise ValueError(f"{type(self).__name__} was fitted on observation dim {self.observation_dim_} and "
                             f"action dim {self.action_dim_}, got observation dim {got[0]} and action dim {got[1]}")

    def _finite_inputs(self, data: Transitions) -> tuple[Transitions, torch.Tensor | None]:
        """``data`` on the detector's device with non-finite rows zeroed, and the mask of finite rows (None when
        all rows are finite). Rows are zeroed rather than indexed out, so sequence models keep their time steps."""
        self._check_dims(data)
        device = self.device
        if data.observation.device != device:
            data = Transitions(*(t.to(device) for t in data[:3]), data.episode)
        if data.all_finite():
            return data, None
        finite = data.finite_mask()
        keep = finite.unsqueeze(-1)
        data = Transitions(*(torch.nan_to_num(t * keep, nan=0.0, posinf=0.0, neginf=0.0) for t in data[:3]),
                           data.episode)
        return data, finite

    @staticmethod
    def _guard_scores(scores: torch.Tensor, finite: torch.Tensor | None) -> torch.Tensor:
        """``scores`` as float32 on CPU, ``+inf`` where the input was non-finite or the score is NaN or ``-inf``
        (a numerical failure: no transition is more in-distribution than every other)."""
        scores = scores.float().nan_to_num(nan=math.inf, posinf=math.inf, neginf=math.inf)
        if finite is not None:
            scores = torch.where(finite, scores, math.inf)
        return scores.cpu()

    def _safe_score(self, data: Transitions) -> torch.Tensor:
        """``_score`` of every transition, ``+inf`` where s, a or s' is non-finite or the score is NaN.

        Only when there are non-finite rows does this cost more than a handful of tensor ops beyond the model.
        """
        data, finite = self._finite_inputs(data)
        if len(data) == 0:  # some models (scikit-learn's) refuse empty input
            return torch.empty(0)
        with torch.no_grad():
            scores = self._score(data)
        return self._guard_scores(scores, finite)

    @property
    def device(self) -> torch.device:
        tensor = next(itertools.chain(self.buffers(), self.parameters()), None)  # the first one: read per step
        return torch.device("cpu") if tensor is None else tensor.device

    def score(self, transitions: TensorDictBase) -> torch.Tensor:
        """Anomaly score of every transition, shape ``transitions.batch_size`` (float32, higher = more OOD)."""
        self._require_fitted()
        data = read_transitions(transitions, self.keys)
        return self._safe_score(data).reshape(transitions.batch_size)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``score_key`` ([*batch, 1]) into ``tensordict``."""
        tensordict.set(self.score_key, self.score(tensordict).unsqueeze(-1))
        return tensordict

    # ----------------------------------------------------------------------------------------- thresholds
    def calibrate(self, validation: TensorDictBase, rule: str = "max", k: float = 1.5, q: float = 0.99):
        """Set ``threshold_`` from in-distribution ``validation`` transitions by ``rule``; returns ``self``.

        Rules (:func:`torchrl_ood.thresholds.compute_threshold`): ``"max"`` (the largest validation score, the
        paper's choice), ``"k_max"`` (``k`` times it), ``"mean"``, ``"quantile"`` (the ``q``-quantile: about
        ``1 - q`` of nominal steps are flagged). ``calibration_`` records the rule and the score summary.
        """
        k, q = float(k), float(q)  # numpy / torch numbers would make the header unserialisable at save()
        scores = self.score(validation)
        self.threshold_ = compute_threshold(scores, rule, k=k, q=q)
        self.calibration_ = {"rule": rule, "k": k, "q": q, "n": int(scores.numel()),
                             "mean": float(scores.mean()), "max": float(scores.max())}
        return self

    def predict(self, transitions: TensorDictBase) -> torch.Tensor:
        """Boolean OOD flags (score > ``threshold_``), shape ``transitions.batch_size``."""
        if self.threshold_ is None:
            raise NotFittedError("no threshold: call calibrate(validation, rule=...) first")
        return self.score(transitions) > self.threshold_

    # ----------------------------------------------------------------------------------------- online
    def init_state(self, batch_shape: torch.Size) -> torch.Tensor | None:
        """Per-sub-env state for online scoring (None for detectors without memory)."""
        return None

    def reset_state(self, state: torch.Tensor | None, mask: torch.Tensor | None) -> torch.Tensor | None:
        """Reset the state of the sub-envs where ``mask`` [*batch] is True (all of them if ``mask`` is None)."""
        return state

    def score_step(self, observation, action, next_observation, state=None):
        """Score one step of a (batched) env: tensors [*batch, dim]; returns (scores [*batch], new state)."""
        batch = observation.shape[:-1]
        n = batch.numel()
        data = Transitions(observation.reshape(n, -1).float(), action.reshape(n, -1).float(),
                           next_observation.reshape(n, -1).float(), sub_env_index(n))
        data, finite = self._finite_inputs(data)
        with torch.no_grad():
            scores, state = self._score_step(data, state)
        return self._guard_scores(scores, finite).reshape(batch), state

    def step_scorer(self, batch_shape: torch.Size, backend: str = "torch") -> StepScorer:
        """:meth:`score_step` prepared for ``batch_shape`` sub-envs, without its per-call checks.

        Returns ``step(observation, action, next_observation, state) -> (scores [*batch], state)``, equal to
        ``score_step`` to float32 rounding for inputs that meet its preconditions: finite, float32, on the
        detector's device, of the fitted dims. ``OODTransform`` checks the dims when attached to an env, builds the
        scorer at reset and checks finiteness on every step (non-finite steps go to ``score_step``), so that
        per-step work is the arithmetic. A scorer with the attribute ``checks_inputs = True`` takes non-finite
        inputs too and scores them as ``score_step`` does (``OODTransform`` then skips its check); one with the
        attribute ``last_attribution``, (state, attribution) of its last step, attributes as it scores
        (``OODTransform`` writes that attribution for that state instead of calling ``state_attribution``). The
        scorer may hold a snapshot of the detector's tensors: build a new one after changing the detector. The scores are
        not guarded (NaN stays NaN): the caller validates them.

        The default wraps ``_score_step`` (a subclass that overrides ``score_step`` gets that instead); detectors
        with a faster single-step form override this, and may offer other ``backend`` s than ``"torch"``.
        """
        self._require_fitted()
        if backend != "torch":
            raise ValueError(f"{type(self).__name__} has only the 'torch' step scorer, got backend={backend!r}")
        if type(self).score_step is not OODDetector.score_step:
            return self.score_step
        batch = torch.Size(batch_shape)
        n = batch.numel()
        episode, score_step = sub_env_index(n), self._score_step

        def step(observation, action, next_observation, state=None):
            data = Transitions(observation.reshape(n, -1), action.reshape(n, -1), next_observation.reshape(n, -1),
                               episode)
            with torch.no_grad():
                scores, state = score_step(data, state)
            return scores.reshape(batch), state

        return step

    def _score_step(self, data: Transitions, state):
        """Scores [n] of one step of n sub-envs (finite rows, ``episode`` = sub-env index) and the new state.

        Memoryless detectors score the step like any batch; sequence models advance ``state`` (as made by
        ``init_state``: [*batch, ...]) by one step.
        """
        return self._score(data), state

    # ----------------------------------------------------------------------------------------- attribution
    @property
    def supports_attribution(self) -> bool:
        """True for detectors that say which observation dimensions drive the score (``attribute``,
        ``state_attribution``); ``OODTransform`` then writes ``("next", "ood_attribution")``."""
        return False

    def attribute(self, transitions: TensorDictBase) -> torch.Tensor:
        """Each observation dimension's share of the score: [*batch, observation_dim] (if supported)."""
        raise NotImplementedError(f"{type(self).__name__} does not attribute its score to observation dimensions")

    def state_attribution(self, state) -> torch.Tensor:
        """The attribution [*batch, observation_dim] of the step that produced the online ``state``."""
        raise NotImplementedError(f"{type(self).__name__} does not attribute its score to observation dimensions")

    # ----------------------------------------------------------------------------------------- compatibility
    def check_compatible(self, observation_shape: torch.Size | None = None, action_shape: torch.Size | None = None):
        """Raise ``ValueError`` naming expected and actual dims if an env's specs do not match this detector."""
        self._require_fitted()
        for name, shape, expected in (("observation", observation_shape, self.observation_dim_),
                                      ("action", action_shape, self.action_dim_)):
            if shape is not None and (len(shape) == 0 or shape[-1] != expected):
                raise ValueError(f"{type(self).__name__} was fitted on {name} dim {expected}, but the env's "
                                 f"{name} spec has shape {list(shape)}")

    # ----------------------------------------------------------------------------------------- persistence
    def _state_tensors(self) -> dict[str, torch.Tensor]:
        """Tensors that, with ``get_params`` and the fitted dims, restore the detector (default: state_dict)."""
        return dict(self.state_dict())

    def _load_state_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        self.load_state_dict(tensors)

    def save(self, path: str | os.PathLike) -> None:
        """Write the fitted detector (weights, normalisation, threshold, keys, dims, version) to ``path``.

        Raises ``ValueError`` for a threshold that is not ``None`` or a finite number (it would never flag).
        """
        self._require_fitted()
        check_threshold(self.threshold_)
        meta = {
            "class": type(self).__name__,
            "params": self.get_params(),
            "observation_dim": self.observation_dim_,
            "action_dim": self.action_dim_,
            "threshold": self.threshold_,
            "calibration": self.calibration_,
        }
        save_tensors(path, self._state_tensors(), kind="ood-detector", metadata=meta)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "OODDetector":
        """Read a detector written by :meth:`save` (any detector class when called on ``OODDetector``)."""
        tensors, meta = load_tensors(path, kind="ood-detector")
        try:
            name, params = str(meta["class"]), meta["params"]
            obs_dim, act_dim = int(meta["observation_dim"]), int(meta["action_dim"])
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(f"{path}: incomplete detector metadata ({e})") from None
        klass = OODDetector._registry.get(name)
        if klass is None:
            raise CheckpointError(f"{path}: unknown detector class {name!r}; known: {sorted(OODDetector._registry)}")
        if not issubclass(klass, cls):
            raise CheckpointError(f"{path}: holds a {name}, not a {cls.__name__}")
        try:
            if not isinstance(params, dict):
                raise TypeError(f"params is a {type(params).__name__}, not a dict")
            threshold = check_threshold(meta.get("threshold"))
            detector = klass(**params)
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{path}: invalid {name} metadata: {e}") from None
        detector.observation_dim_, detector.action_dim_ = obs_dim, act_dim
        try:
            detector._load_state_tensors(tensors)
        except (RuntimeError, KeyError, ValueError) as e:
            raise CheckpointError(f"{path}: weights do not match a {name} with these parameters: {e}") from None
        detector.threshold_ = threshold
        detector.calibration_ = meta.get("calibration")
        return detector
