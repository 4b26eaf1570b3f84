"""Perturbation transforms: out-of-distribution on demand, switched on mid-episode, with ground-truth labels.

Every perturbation is a TorchRL :class:`~torchrl.envs.transforms.Transform` driven by one
:class:`InjectionSchedule`: it is inactive for the transitions ``t < onset`` of an episode and active for every
transition ``t >= onset`` (``t`` counts the steps since the sub-env's last reset, from 0). Each one writes the
ground truth ``("next", "ood_label")`` (bool, ``[*batch, 1]``): ``True`` exactly for the transitions it affects;
reset writes ``False``. Several perturbations on one env OR their labels.

Composition rule: a perturbation wraps the env *under* the OOD monitor, in its own ``TransformedEnv``, so the
monitor and the rollout keep the policy's own action while the physics receives the perturbed one::

    env = TransformedEnv(TransformedEnv(base, ActionOffset(0.2)), OODTransform(detector), auto_unwrap=False)

Physics perturbations (:class:`BodyMassFactor`, :class:`ExternalForce`, :class:`PhysicsParameter`) edit the
MuJoCo model / data of one GymEnv or DMControlEnv. The workers of a ``ParallelEnv`` hold pickled copies of their
env, so put a physics perturbation inside each worker's env factory (``ParallelEnv(2, lambda: TransformedEnv(
make_base(), BodyMassFactor(1.5)))``); appending one to a batched env raises an error that says so. Give each
worker its own ``seed`` if the workers should draw different onsets.

Example:
    >>> from torchrl.envs import GymEnv, TransformedEnv
    >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), ActionOffset(0.2, schedule=InjectionSchedule(step=10)))
    >>> td = env.rollout(20)
    >>> td["next", "ood_label"][:, 0].nonzero()[0].item()
    10
"""
from __future__ import annotations

import difflib
import math
import warnings
from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase
from torchrl.envs.transforms import Compose, Transform

__all__ = [
    "InjectionSchedule",
    "ScheduledPerturbation",
    "ActionOffset",
    "ActionFactor",
    "ActionNoise",
    "action_perturbations",
    "BodyMassFactor",
    "ExternalForce",
    "PhysicsParameter",
    "SensorNoise",
    "SensorShutdown",
    "SensorCalibration",
    "SensorDrift",
    "mujoco_physics",
]

LABEL_KEY = "ood_label"


def resolve_seed(seed: int | None) -> int:
    """``seed`` as an int, or for ``None`` a fresh one from the operating system's entropy.

    Never from torch's global generator: an unseeded perturbation must not shift the user's random stream.

    Example:
        >>> _ = torch.manual_seed(0); expected = torch.rand(1)
        >>> _ = torch.manual_seed(0); _ = resolve_seed(None); bool(torch.rand(1) == expected)
        True
    """
    return int(np.random.SeedSequence().entropy % 2**62) if seed is None else int(seed)


class InjectionSchedule:
    """When a perturbation switches on: a fixed step, or a step drawn uniformly per episode and per sub-env.

    The onset is the index of the first perturbed transition (0 = from the first step after reset). Draws are a
    pure function of ``(seed, sub-env index, episode index)``, so every transform that shares one schedule (or an
    equal one) switches on at the same step, and a seeded run replays exactly.

    Args:
        step: fixed onset for every episode. Give either ``step`` or ``horizon``.
        low: smallest drawn onset (the paper draws in ``[2, episode length)``).
        horizon: drawn onsets are ``< horizon``.
        magnitude: strength of the perturbation, for sweeps: ``0`` is nominal, ``1`` the perturbation as given;
            each transform interpolates its parameter linearly (factor ``1 + m (f - 1)``, offset ``m o``, ...).
        seed: seeds the draws; ``None`` takes a fresh seed from the OS (never from torch's global generator).

    Example:
        >>> sched = InjectionSchedule(low=2, horizon=1000, seed=0)
        >>> sched.onsets(torch.tensor([0, 1]), torch.tensor([0, 0])).tolist()  # two sub-envs, first episode
        [850, 523]
        >>> InjectionSchedule(step=10).onsets(torch.tensor([0]), torch.tensor([3])).tolist()
        [10]
    """

    def __init__(
        self,
        step: int | None = None,
        *,
        low: int = 2,
        horizon: int | None = None,
        magnitude: float = 1.0,
        seed: int | None = None,
    ):
        if (step is None) == (horizon is None):
            raise ValueError("InjectionSchedule needs either a fixed `step` or a `horizon` to draw [low, horizon) from")
        if step is not None and step < 0:
            raise ValueError(f"injection step must be >= 0, got {step}")
        if horizon is not None and not 0 <= low < horizon:
            raise ValueError(f"need 0 <= low < horizon, got low={low}, horizon={horizon}")
        if not math.isfinite(magnitude) or magnitude < 0:
            raise ValueError(f"magnitude must be a finite number >= 0, got {magnitude}")
        self.step = step
        self.low = low
        self.horizon = horizon
        self.magnitude = float(magnitude)
        if seed is not None and seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.seed = resolve_seed(seed)

    def onsets(self, index: torch.Tensor, episode: torch.Tensor) -> torch.Tensor:
        """Onset steps (int64) for the sub-envs ``index`` in their episodes ``episode`` (1-D tensors, same length)."""
        if self.step is not None:
            return torch.full(index.shape, self.step, dtype=torch.int64)
        draws = [np.random.default_rng([self.seed, i, e]).integers(self.low, self.horizon)
                 for i, e in zip(index.tolist(), episode.tolist())]
        return torch.tensor(draws, dtype=torch.int64).reshape(index.shape)

    def __repr__(self) -> str:
        when = f"step={self.step}" if self.step is not None else f"low={self.low}, horizon={self.horizon}"
        return f"InjectionSchedule({when}, magnitude={self.magnitude}, seed={self.seed})"


def _always() -> InjectionSchedule:
    return InjectionSchedule(step=0)


def _reset_mask(tensordict: TensorDictBase | None, batch_size: torch.Size) -> torch.Tensor:
    """Which sub-envs a reset concerns, as a bool tensor of ``batch_size`` (all of them without a "_reset" entry)."""
    mask = None if tensordict is None else tensordict.get("_reset", None)
    if mask is None:
        return torch.ones(batch_size, dtype=torch.bool)
    mask = mask.to("cpu", torch.bool)
    if mask.ndim > len(batch_size):
        mask = mask.flatten(len(batch_size)).any(-1)
    return mask.reshape(batch_size)


def _scaled_factor(factor: float, magnitude: float) -> float:
    return 1.0 + magnitude * (factor - 1.0)


class ScheduledPerturbation(Transform):
    """Base of every perturbation: per-sub-env step clocks, onsets from an :class:`InjectionSchedule`, labels.

    Subclasses act through three hooks, given bool masks over the batch: ``_on_reset(mask, tensordict_reset)``
    after the sub-envs in ``mask`` were reset, ``_perturb_next(next_tensordict, active)`` on the step output (sensor
    corruption), ``_prepare(active)`` before the next transition of the sub-envs in ``active`` (physics), and
    :meth:`active` tells whether the current transition is perturbed (actions).

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> class Silence(ScheduledPerturbation):  # zero the reward once perturbed
        ...     def _perturb_next(self, next_td, active):
        ...         next_td["reward"] = torch.where(active.unsqueeze(-1), 0.0, next_td["reward"])
        ...         return next_td
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), Silence(schedule=InjectionSchedule(step=3)))
        >>> env.rollout(5)["next", "reward"][3:].abs().sum().item()
        0.0
    """

    is_perturbation = True  # OODTransform warns when it shares a Compose with one (it would see its effect)

    def __init__(self, *, schedule: InjectionSchedule | None = None, in_keys=None, out_keys=None,
                 in_keys_inv=None, out_keys_inv=None):
        super().__init__(in_keys=in_keys or [], out_keys=out_keys, in_keys_inv=in_keys_inv or [],
                         out_keys_inv=out_keys_inv)
        if schedule is not None and not isinstance(schedule, InjectionSchedule):
            raise TypeError(f"schedule must be an InjectionSchedule, got {type(schedule).__name__}")
        self.schedule = schedule if schedule is not None else _always()
        self._init_state()

    def _init_state(self) -> None:
        """Per-env state, fresh in a new transform and in a clone (subclasses extend it)."""
        self._clock: torch.Tensor | None = None  # steps since reset, per sub-env
        self._onset: torch.Tensor | None = None
        self._warned_unperturbed = False
        self._episode: torch.Tensor | None = None

    def reseed(self, seed: int) -> None:
        """Replay from ``seed``: the episode counters restart (onsets are drawn again from episode 0) and every noise
        generator is reseeded. The envs of :func:`torchrl_ood.envs.make_env` call it from ``set_seed``."""
        self._clock = self._onset = self._episode = None
        generators = [v for v in vars(self).values() if isinstance(v, torch.Generator)]
        for offset, generator in enumerate(generators):
            generator.manual_seed(int(seed) + offset)

    def clone(self):
        """A copy with the same parameters and schedule, detached from any env, with fresh state and RNG copies."""
        copy = super().clone()
        copy._init_state()
        for name, value in vars(copy).items():
            if isinstance(value, torch.Generator):
                generator = torch.Generator()
                generator.set_state(value.get_state())
                setattr(copy, name, generator)
        return copy

    @property
    def magnitude(self) -> float:
        return self.schedule.magnitude

    # ---- per-sub-env state -------------------------------------------------------------------------------
    def _ensure_state(self, batch_size: torch.Size) -> None:
        if self._clock is not None and self._clock.shape == batch_size:
            return
        self._clock = torch.zeros(batch_size, dtype=torch.int64)
        self._episode = torch.full(batch_size, -1, dtype=torch.int64)
        self._onset = torch.zeros(batch_size, dtype=torch.int64)
        self._new_episodes(torch.ones(batch_size, dtype=torch.bool))

    def _new_episodes(self, mask: torch.Tensor) -> None:
        # out of place: a clone never shares these tensors
        self._clock = torch.where(mask, 0, self._clock)
        self._episode = self._episode + mask.long()
        index = torch.arange(mask.numel()).reshape(mask.shape)[mask]
        onset = self._onset.clone()
        onset[mask] = self.schedule.onsets(index, self._episode[mask])
        self._onset = onset

    def active(self, batch_size: torch.Size | None = None) -> torch.Tensor:
        """Bool mask over the batch: is the transition about to be taken perturbed?"""
        if batch_size is not None:
            self._ensure_state(batch_size)
        return self._clock >= self._onset

    @property
    def onset(self) -> torch.Tensor:
        """The current episode's onset step per sub-env (int64, batch-shaped)."""
        return self._onset

    def _warn_if_never_perturbed(self, mask: torch.Tensor) -> None:
        """Warn (once per transform) when an episode ends before its onset: it was labelled nominal throughout."""
        ended = mask & (self._episode >= 0) & (self._clock > 0) & (self._clock <= self._onset)
        if not self._warned_unperturbed and bool(ended.any()):
            self._warned_unperturbed = True
            i = int(ended.nonzero()[0][0]) if ended.dim() else 0
            warnings.warn(f"{type(self).__name__}: an episode ended after {int(self._clock.reshape(-1)[i])} steps, "
                          f"before its onset step {int(self._onset.reshape(-1)[i])}: nothing was perturbed and every "
                          "label is False (metrics of such episodes are NaN); draw onsets within the episode length "
                          "(InjectionSchedule(horizon=...)) or use an earlier step", UserWarning, stacklevel=2)

    # ---- TorchRL hooks -------------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch_size = tensordict_reset.batch_size
        if self._clock is None or self._clock.shape != batch_size:
            self._ensure_state(batch_size)
            mask = torch.ones(batch_size, dtype=torch.bool)
        else:
            mask = _reset_mask(tensordict, batch_size)
            self._warn_if_never_perturbed(mask)
            self._new_episodes(mask)
        self._on_reset(mask, tensordict_reset)
        # the label of the last transition: False for the sub-envs just reset
        self._write_label(tensordict_reset, self._clock > self._onset)
        self._prepare(self.active())
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch_size = next_tensordict.batch_size
        active = self.active(batch_size)
        next_tensordict = self._perturb_next(next_tensordict, active)
        self._write_label(next_tensordict, active)
        stepped = tensordict.get("_step", None)
        if stepped is None:
            self._clock = self._clock + 1
        else:
            self._clock = self._clock + stepped.to("cpu").reshape(batch_size).long()
        self._prepare(self.active())
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            f"{type(self).__name__} acts during an environment step: append it to a TransformedEnv "
            "(or call `_step(tensordict, next_tensordict)` on step data)."
        )

    def _write_label(self, tensordict: TensorDictBase, label: torch.Tensor) -> None:
        label = label.unsqueeze(-1)
        if tensordict.device is not None:
            label = label.to(tensordict.device)
        existing = tensordict.get(LABEL_KEY, None)
        if existing is not None:
            label = label | existing
        tensordict.set(LABEL_KEY, label)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[LABEL_KEY] = Categorical(
            2, shape=(*observation_spec.shape, 1), dtype=torch.bool, device=observation_spec.device
        )
        return observation_spec

    # ---- subclass hooks --------------------------------------------------------------------------------------
    def _on_reset(self, mask: torch.Tensor, tensordict_reset: TensorDictBase) -> None:
        """Called after the sub-envs in ``mask`` were reset (``tensordict_reset``: the reset output)."""

    def _perturb_next(self, next_tensordict: TensorDictBase, active: torch.Tensor) -> TensorDictBase:
        """Edit the output of a step whose transition was perturbed where ``active``."""
        return next_tensordict

    def _prepare(self, active: torch.Tensor) -> None:
        """Called before the next transition; ``active`` marks the sub-envs it perturbs."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._describe()}, schedule={self.schedule})"

    def _describe(self) -> str:
        return ""


# ============================================================================================================
# Actions
# ============================================================================================================
class _ActionPerturbation(ScheduledPerturbation):
    def __init__(self, *, action_key="action", clip: bool = True, schedule: InjectionSchedule | None = None):
        super().__init__(schedule=schedule, in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.action_key = action_key
        self.clip = clip

    def _init_state(self) -> None:
        super()._init_state()
        self._bounds = None  # (low, high) of the action spec, () if unbounded; read at the first step

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(self.action_key, None)
        if action is None:
            if self.missing_tolerance:
                return tensordict
            raise KeyError(f"{type(self).__name__}: {self.action_key!r} not found in {tensordict}")
        if self._clock is None:
            raise RuntimeError(
                f"{type(self).__name__} perturbs the actions of environment steps and has not seen a reset: append "
                "it to a TransformedEnv (it does not apply to stored data, e.g. in a replay buffer)"
            )
        active = self.active(tensordict.batch_size)
        mask = active.reshape(*active.shape, *([1] * (action.ndim - active.ndim))).to(action.device)
        perturbed = self._perturb_action(action)
        if self.clip:
            perturbed = self._clip(perturbed)
        tensordict.set(self.action_key, torch.where(mask, perturbed, action))
        return tensordict

    def _clip(self, action: torch.Tensor) -> torch.Tensor:
        if self._bounds is None:
            parent = self.parent
            spec = parent.full_action_spec[self.action_key] if parent is not None else None
            self._bounds = (spec.space.low, spec.space.high) if isinstance(spec, Bounded) else ()
        if not self._bounds:
            return action
        low, high = self._bounds
        return action.clamp(low.to(action.device), high.to(action.device))

    def set_container(self, container) -> None:
        super().set_container(container)
        parent = self.parent
        if parent is not None:
            shape = parent.full_action_spec[self.action_key].shape
            for name, value in self._parameters_to_check():
                try:
                    torch.broadcast_shapes(value.shape, shape)
                except RuntimeError:
                    raise ValueError(
                        f"{type(self).__name__}: {name} of shape {tuple(value.shape)} does not fit the action of "
                        f"shape {tuple(shape)}"
                    ) from None

    def _parameters_to_check(self) -> list[tuple[str, torch.Tensor]]:
        return []

    def _perturb_action(self, action: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class ActionOffset(_ActionPerturbation):
    """Adds a constant offset to the action sent to the env from the injection step on, then clips to the spec.

    Args:
        offset: scalar, or one value per action dimension.
        action_key: the action entry. clip: clip to the action spec's bounds (default ``True``).
        schedule: the :class:`InjectionSchedule` (default: from the first step).

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), ActionOffset(0.2, schedule=InjectionSchedule(step=5)))
        >>> td = env.rollout(10)
        >>> td["next", "ood_label"].sum().item()  # steps 5..9 perturbed; td["action"] is the policy's own
        5
    """

    def __init__(self, offset: float | Sequence[float], *, action_key="action", clip: bool = True,
                 schedule: InjectionSchedule | None = None):
        super().__init__(action_key=action_key, clip=clip, schedule=schedule)
        self.offset = torch.as_tensor(offset, dtype=torch.float32)
        if not torch.isfinite(self.offset).all():
            raise ValueError(f"ActionOffset: offset must be finite, got {self.offset.tolist()}")

    def _perturb_action(self, action):
        return action + self.magnitude * self.offset.to(action)

    def _parameters_to_check(self):
        return [("offset", self.offset)]

    def _describe(self):
        return f"offset={self.offset.tolist()}"


class ActionFactor(_ActionPerturbation):
    """Multiplies the action sent to the env by a factor from the injection step on, then clips to the spec.

    Args:
        factor: scalar, or one value per action dimension (``1`` is nominal).
        action_key, clip, schedule: as :class:`ActionOffset`.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), ActionFactor(1.5, schedule=InjectionSchedule(step=5)))
    """

    def __init__(self, factor: float | Sequence[float], *, action_key="action", clip: bool = True,
                 schedule: InjectionSchedule | None = None):
        super().__init__(action_key=action_key, clip=clip, schedule=schedule)
        self.factor = torch.as_tensor(factor, dtype=torch.float32)
        if not torch.isfinite(self.factor).all():
            raise ValueError(f"ActionFactor: factor must be finite, got {self.factor.tolist()}")

    def _perturb_action(self, action):
        return action * _scaled_factor(self.factor.to(action), self.magnitude)

    def _parameters_to_check(self):
        return [("factor", self.factor)]

    def _describe(self):
        return f"factor={self.factor.tolist()}"


class ActionNoise(_ActionPerturbation):
    """Adds IID Gaussian noise (seeded) to the action sent to the env from the injection step on, then clips.

    Args:
        std: noise standard deviation (>= 0), scalar or per dimension. mean: noise mean (default 0).
        seed: seeds the noise generator (``None``: a fresh seed from the OS, see :func:`resolve_seed`).
        action_key, clip, schedule: as :class:`ActionOffset`.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), ActionNoise(0.2, seed=0))
    """

    def __init__(self, std: float | Sequence[float], *, mean: float = 0.0, seed: int | None = None,
                 action_key="action", clip: bool = True, schedule: InjectionSchedule | None = None):
        super().__init__(action_key=action_key, clip=clip, schedule=schedule)
        self.std = torch.as_tensor(std, dtype=torch.float32)
        if not (torch.isfinite(self.std) & (self.std >= 0)).all():
            raise ValueError(f"ActionNoise: std must be finite and >= 0, got {self.std.tolist()}")
        if not math.isfinite(mean):
            raise ValueError(f"ActionNoise: mean must be finite, got {mean}")
        self.mean = float(mean)
        self.generator = torch.Generator()
        self.generator.manual_seed(resolve_seed(seed))

    def _perturb_action(self, action):
        eps = torch.randn(action.shape, generator=self.generator, dtype=action.dtype).to(action.device)
        return action + self.magnitude * (self.mean + self.std.to(action) * eps)

    def _parameters_to_check(self):
        return [("std", self.std)]

    def _describe(self):
        return f"mean={self.mean}, std={self.std.tolist()}"


def action_perturbations(
    *,
    offset: float | Sequence[float] | None = None,
    factor: float | Sequence[float] | None = None,
    std: float | Sequence[float] | None = None,
    schedule: InjectionSchedule | None = None,
    seed: int | None = None,
) -> Compose:
    """The paper's combined action fault: ``clip((a + offset) * factor + noise)``, sharing one schedule.

    ``Compose`` inverts its transforms from the last to the first, so the offset is placed last; only the final
    result is clipped, as the simulator's control range does.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> t = action_perturbations(offset=0.2, factor=1.5, std=0.2, schedule=InjectionSchedule(step=3), seed=0)
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), t)
    """
    schedule = schedule if schedule is not None else _always()
    steps: list[_ActionPerturbation] = []
    if std is not None:
        steps.append(ActionNoise(std, seed=seed, schedule=schedule))
    if factor is not None:
        steps.append(ActionFactor(factor, schedule=schedule))
    if offset is not None:
        steps.append(ActionOffset(offset, schedule=schedule))
    if not steps:
        raise ValueError("action_perturbations needs at least one of offset, factor, std")
    for t in steps[1:]:
        t.clip = False  # applied first: only the final action (steps[0]) is clipped
    return Compose(*steps)


# ============================================================================================================
# Physics
# ============================================================================================================
def mujoco_physics(env: EnvBase) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The raw ``(MjModel, MjData)`` under a TorchRL GymEnv / DMControlEnv, through any TransformedEnv layers.

    Raises ``TypeError`` for batched envs (physics perturbations belong in each worker's factory) and for envs
    without MuJoCo physics.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl.envs import StepCounter
        >>> model, data = mujoco_physics(TransformedEnv(GymEnv("HalfCheetah-v5"), StepCounter()))
        >>> model.nbody
        8
    """
    base = env
    while isinstance(base, TransformedEnv):
        base = base.base_env
    if isinstance(base, BatchedEnvBase):
        raise TypeError(
            f"physics perturbations need one MuJoCo env, not a {type(base).__name__}: worker envs are copies, so "
            "put the perturbation inside each worker's env factory, e.g. "
            "ParallelEnv(2, lambda: TransformedEnv(make_base(), BodyMassFactor(1.5)))"
        )
    inner = getattr(base, "_env", None)
    physics = getattr(inner, "physics", None)  # dm-control
    if physics is not None and hasattr(physics, "model"):
        return physics.model.ptr, physics.data.ptr
    unwrapped = getattr(inner, "unwrapped", None)  # gymnasium
    model, data = getattr(unwrapped, "model", None), getattr(unwrapped, "data", None)
    if isinstance(model, mujoco.MjModel) and isinstance(data, mujoco.MjData):
        return model, data
    raise TypeError(
        f"{type(base).__name__} has no MuJoCo physics: physics perturbations need a gymnasium-MuJoCo GymEnv "
        "(env.unwrapped.model / .data) or a DMControlEnv (env.physics)"
    )


def _names(model: mujoco.MjModel, obj: mujoco.mjtObj, count: int) -> list[str | None]:
    return [mujoco.mj_id2name(model, obj, i) for i in range(count)]


def _body_ids(model: mujoco.MjModel, bodies: Sequence[str]) -> list[int]:
    names = _names(model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
    ids = []
    for b in bodies:
        if b not in names:
            valid = ", ".join(n for n in names if n)
            raise ValueError(f"body {b!r} not found; valid bodies: {valid}")
        ids.append(names.index(b))
    return ids


# Model fields that mj_setConst derives from masses, inertias, gears, ... : restored with the edited fields.
_DERIVED_FIELDS = (
    "body_subtreemass", "body_invweight0", "dof_invweight0", "dof_M0", "tendon_invweight0", "tendon_length0",
    "actuator_acc0", "actuator_length0", "cam_pos0", "cam_poscom0", "cam_mat0", "light_pos0", "light_poscom0",
    "light_dir0",
)
_STATE_SIG = mujoco.mjtState.mjSTATE_INTEGRATION


def _set_const_keep_state(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Recompute the model's derived constants without disturbing the current simulation state."""
    state = np.empty(mujoco.mj_stateSize(model, _STATE_SIG))
    mujoco.mj_getState(model, data, state, _STATE_SIG)
    mujoco.mj_setConst(model, data)  # overwrites qpos
    mujoco.mj_setState(model, data, state, _STATE_SIG)
    mujoco.mj_forward(model, data)


class _PhysicsPerturbation(ScheduledPerturbation):
    """Binds to one MuJoCo env when appended; restores the nominal values before every reset."""

    def _init_state(self) -> None:
        super()._init_state()
        self._model = None
        self._data = None
        self._applied = False

    def set_container(self, container) -> None:
        super().set_container(container)
        if self.parent is not None:  # a Compose not yet in an env binds at its first reset
            self._bind()

    def _bind(self) -> None:
        if self._model is None:
            if self.parent is None:
                raise RuntimeError(
                    f"{type(self).__name__} edits the physics of the MuJoCo env it is appended to: use it in a "
                    "TransformedEnv over a GymEnv / DMControlEnv"
                )
            self._model, self._data = mujoco_physics(self.parent)
            self._validate()

    def _reset_env_preprocess(self, tensordict):
        self._bind()
        if self._applied and _reset_mask(tensordict, torch.Size([])).any():
            self._restore()
            self._applied = False
        return tensordict

    def _prepare(self, active: torch.Tensor) -> None:
        self._bind()
        if bool(active.any()):
            if not self._applied:
                self._engage()
                self._applied = True
            self._each_step()

    def _validate(self) -> None:
        """Resolve names / indices against the model; raise a clear error if they do not exist."""

    def _engage(self) -> None:
        raise NotImplementedError

    def _restore(self) -> None:
        raise NotImplementedError

    def _each_step(self) -> None:
        """Re-applied before every perturbed transition."""


class _ModelFieldPerturbation(_PhysicsPerturbation):
    """Edits model arrays at the onset (then recomputes derived constants); restores copies at reset."""

    def _snapshot(self, fields: Sequence[str]) -> None:
        fields = list(fields) + [f for f in _DERIVED_FIELDS if hasattr(self._model, f)]
        self._nominal = {f: _resolve_field(self._model, f).copy() for f in dict.fromkeys(fields)}

    def _restore(self) -> None:
        for f, value in self._nominal.items():
            np.copyto(_resolve_field(self._model, f), value)
        mujoco.mj_forward(self._model, self._data)

    def _recompute(self) -> None:
        _set_const_keep_state(self._model, self._data)


class BodyMassFactor(_ModelFieldPerturbation):
    """Scales body masses (and their inertias) from the injection step on; nominal values restored at reset.

    Derived constants (subtree masses, inverse weights, ...) are recomputed with ``mj_setConst`` inside a
    ``mj_getState`` / ``mj_setState`` + ``mj_forward`` bracket, so the current state is not disturbed.

    Args:
        factor: mass factor (> 0; 1 is nominal).
        bodies: body names; ``None`` scales every body.
        schedule: the :class:`InjectionSchedule` (default: from the first step).

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), BodyMassFactor(1.5, schedule=InjectionSchedule(step=2)))
        >>> model, _ = mujoco_physics(env)
        >>> nominal = model.body_mass.sum()
        >>> _ = env.rollout(3)
        >>> round(float(model.body_mass.sum() / nominal), 6)
        1.5
    """

    def __init__(self, factor: float, bodies: Sequence[str] | None = None, *,
                 schedule: InjectionSchedule | None = None):
        super().__init__(schedule=schedule)
        if not (math.isfinite(factor) and factor > 0):
            raise ValueError(f"BodyMassFactor: factor must be > 0, got {factor}")
        self.factor = float(factor)
        self.bodies = None if bodies is None else [bodies] if isinstance(bodies, str) else list(bodies)

    def _validate(self):
        self._ids = list(range(self._model.nbody)) if self.bodies is None else _body_ids(self._model, self.bodies)
        self._snapshot(["body_mass", "body_inertia"])

    def _engage(self):
        f = _scaled_factor(self.factor, self.magnitude)
        self._model.body_mass[self._ids] *= f
        self._model.body_inertia[self._ids] *= f
        self._recompute()

    def _describe(self):
        return f"factor={self.factor}, bodies={self.bodies or 'all'}"


class ExternalForce(_PhysicsPerturbation):
    """Applies a constant force and torque (world frame, at the body's centre of mass) from the injection step on.

    ``mj_resetData`` (every reset) zeroes ``xfrc_applied``; this transform writes it again before every perturbed
    transition and restores the nominal row before reset.

    Args:
        body: the body name.
        force: six values ``(fx, fy, fz, tx, ty, tz)`` in the world frame.
        schedule: the :class:`InjectionSchedule` (default: from the first step).

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), ExternalForce("ffoot", (-15, 0, 0, 0, 0, 0)))
        >>> _ = env.rollout(2)
        >>> model, data = mujoco_physics(env)
        >>> data.xfrc_applied[model.body("ffoot").id].tolist()
        [-15.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    """

    def __init__(self, body: str, force: Sequence[float], *, schedule: InjectionSchedule | None = None):
        super().__init__(schedule=schedule)
        force = np.asarray(force, dtype=np.float64)
        if force.shape != (6,) or not np.isfinite(force).all():
            raise ValueError(f"ExternalForce: force must be 6 finite values (fx, fy, fz, tx, ty, tz), got {force}")
        if not isinstance(body, str):
            raise TypeError(f"ExternalForce: body must be a body name, got {body!r}")
        self.body = body
        self.force = force

    def _validate(self):
        (self._id,) = _body_ids(self._model, [self.body])
        self._nominal_row = self._data.xfrc_applied[self._id].copy()

    def _engage(self):
        pass  # written before every perturbed transition by _each_step

    def _each_step(self):
        self._data.xfrc_applied[self._id] = self._nominal_row + self.magnitude * self.force

    def _restore(self):
        self._data.xfrc_applied[self._id] = self._nominal_row

    def _describe(self):
        return f"body={self.body!r}, force={self.force.tolist()}"


# prefix of a model field -> the object type whose names index its first axis
_FIELD_OBJECTS = {
    "body_": ("body", mujoco.mjtObj.mjOBJ_BODY, "nbody"),
    "jnt_": ("joint", mujoco.mjtObj.mjOBJ_JOINT, "njnt"),
    "geom_": ("geom", mujoco.mjtObj.mjOBJ_GEOM, "ngeom"),
    "site_": ("site", mujoco.mjtObj.mjOBJ_SITE, "nsite"),
    "actuator_": ("actuator", mujoco.mjtObj.mjOBJ_ACTUATOR, "nu"),
    "tendon_": ("tendon", mujoco.mjtObj.mjOBJ_TENDON, "ntendon"),
}


def _field_names(model: mujoco.MjModel) -> list[str]:
    out = [n for n in dir(model) if not n.startswith("_") and isinstance(getattr(model, n, None), np.ndarray)]
    out += [f"opt.{n}" for n in dir(model.opt) if not n.startswith("_")
            and isinstance(getattr(model.opt, n), (np.ndarray, float))]
    return sorted(out)


def _resolve_field(model: mujoco.MjModel, field: str) -> np.ndarray:
    obj = model
    *path, last = field.split(".")
    for part in path:
        obj = getattr(obj, part)
    return getattr(obj, last)


class PhysicsParameter(_ModelFieldPerturbation):
    """Sets, scales or shifts any MuJoCo model field from the injection step on; nominal restored at reset.

    Any numeric field of ``MjModel`` (``"geom_friction"``, ``"actuator_gear"``, ``"dof_damping"``, ...) or of
    ``MjModel.opt`` (``"opt.gravity"``, ``"opt.wind"``, ``"opt.timestep"``), optionally at an index. The first index
    of a per-object field may be a name (``("floor", 0)`` for ``geom_friction``). Derived constants are
    recomputed after the change (without disturbing the state), as for :class:`BodyMassFactor`. MuJoCo combines
    the frictions of two touching geoms with a max by default: to make a floor slippery, lower every geom's friction.

    Args:
        field: the model field.
        value: the new value (``operation="set"``), a factor (``"scale"``) or an increment (``"add"``).
        index: ``None`` (the whole field), an int, a slice or a tuple; a leading name is resolved.
        operation: ``"set"``, ``"scale"`` or ``"add"``.
        schedule: the :class:`InjectionSchedule` (default: from the first step).

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> low_gravity = PhysicsParameter("opt.gravity", -4.9, index=2)
        >>> slippery = PhysicsParameter("geom_friction", 0.2, index=(slice(None), 0), operation="scale")
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), slippery)
        >>> _ = env.rollout(2)
        >>> round(mujoco_physics(env)[0].geom_friction[:, 0].max().item(), 6)  # 0.4 nominal
        0.08
    """

    _OPERATIONS = ("set", "scale", "add")

    def __init__(self, field: str, value, index=None, *, operation: str = "set",
                 schedule: InjectionSchedule | None = None):
        super().__init__(schedule=schedule)
        if operation not in self._OPERATIONS:
            raise ValueError(f"operation must be one of {self._OPERATIONS}, got {operation!r}")
        self.field = field
        self.value = np.asarray(value, dtype=np.float64)
        if not np.isfinite(self.value).all():
            raise ValueError(f"PhysicsParameter: value must be finite, got {value}")
        self.index = index
        self.operation = operation

    def _validate(self):
        valid = _field_names(self._model)
        if self.field not in valid:
            close = difflib.get_close_matches(self.field, valid, n=5)
            raise ValueError(
                f"{self.field!r} is not a MuJoCo model field{'; did you mean ' + ', '.join(close) if close else ''}"
                f"? valid fields: {', '.join(valid)}"
            )
        self._scalar = not isinstance(_resolve_field(self._model, self.field), np.ndarray)
        if self._scalar:
            if self.index is not None:
                raise ValueError(f"{self.field!r} is a scalar: leave index=None")
            self._nominal_scalar = _resolve_field(self._model, self.field)
            self._snapshot([])
            return
        self._index = self._resolve_index(self.index)
        array = _resolve_field(self._model, self.field)
        try:
            target = array[self._index]
            np.broadcast_to(self.value, np.shape(target))
        except (IndexError, ValueError) as err:
            raise ValueError(
                f"index {self.index!r} / value shape {self.value.shape} do not fit {self.field!r} of shape "
                f"{array.shape}: {err}"
            ) from None
        self._snapshot([self.field])

    def _resolve_index(self, index):
        if index is None:
            return ...
        parts = index if isinstance(index, tuple) else (index,)
        if parts and isinstance(parts[0], str):
            prefix = next((p for p in _FIELD_OBJECTS if self.field.startswith(p)), None)
            if prefix is None:
                raise ValueError(f"{self.field!r} is not indexed by object names; use an integer index")
            kind, obj, count = _FIELD_OBJECTS[prefix]
            names = _names(self._model, obj, getattr(self._model, count))
            if parts[0] not in names:
                raise ValueError(f"{kind} {parts[0]!r} not found; valid {kind}s: {', '.join(n for n in names if n)}")
            parts = (names.index(parts[0]), *parts[1:])
        return parts if len(parts) > 1 else parts[0]

    def _target(self, nominal):
        m = self.magnitude
        if self.operation == "set":
            return nominal + m * (self.value - nominal)
        if self.operation == "scale":
            return nominal * (1.0 + m * (self.value - 1.0))
        return nominal + m * self.value

    def _engage(self):
        if self._scalar:
            *path, last = self.field.split(".")
            obj = self._model
            for part in path:
                obj = getattr(obj, part)
            setattr(obj, last, float(self._target(self._nominal_scalar)))
        else:
            array = _resolve_field(self._model, self.field)
            array[self._index] = self._target(array[self._index])
        self._recompute()

    def _restore(self):
        if self._scalar:
            *path, last = self.field.split(".")
            obj = self._model
            for part in path:
                obj = getattr(obj, part)
            setattr(obj, last, self._nominal_scalar)
        super()._restore()

    def _describe(self):
        return f"field={self.field!r}, value={self.value.tolist()}, index={self.index!r}, op={self.operation!r}"


# ============================================================================================================
# Sensors
# ============================================================================================================
class _SensorPerturbation(ScheduledPerturbation):
    """Corrupts chosen observation dimensions of the step output from the injection step on.

    ``dims``: explicit indices (validated against the observation spec), or ``None`` for a random subset of
    ``fraction`` of the dimensions (at least one), redrawn at each reset of each sub-env.
    """

    def __init__(self, *, dims: Sequence[int] | None = None, fraction: float = 1 / 3, observation_key="observation",
                 seed: int | None = None, schedule: InjectionSchedule | None = None):
        super().__init__(schedule=schedule, in_keys=[observation_key], out_keys=[observation_key])
        if dims is not None:
            dims = [int(d) for d in ([dims] if isinstance(dims, int) else dims)]
            if not dims:
                raise ValueError("dims must name at least one observation dimension (or be None)")
        if not 0 < fraction <= 1:
            raise ValueError(f"fraction must be in (0, 1], got {fraction}")
        self.dims = dims
        self.fraction = float(fraction)
        self.observation_key = observation_key
        self.generator = torch.Generator()
        self.generator.manual_seed(resolve_seed(seed))

    def _init_state(self) -> None:
        super()._init_state()
        self._mask: torch.Tensor | None = None  # [*batch, D] dims affected in the current episode

    def _check_dims(self, size: int) -> None:
        if self.dims is not None:
            bad = [d for d in self.dims if not -size <= d < size]
            if bad:
                raise ValueError(
                    f"{type(self).__name__}: dims {bad} out of range for {self.observation_key!r} of size {size}"
                )

    def set_container(self, container) -> None:
        super().set_container(container)
        parent = self.parent
        if parent is not None and self.observation_key in parent.observation_spec.keys(True):
            self._check_dims(parent.observation_spec[self.observation_key].shape[-1])

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.observation_key not in observation_spec.keys(True):
            raise KeyError(f"{type(self).__name__}: {self.observation_key!r} is not an observation of this env")
        self._check_dims(observation_spec[self.observation_key].shape[-1])
        return super().transform_observation_spec(observation_spec)

    def _draw_mask(self, reset: torch.Tensor, size: int) -> None:
        """Redraw the affected dimensions of the sub-envs in ``reset``."""
        if self._mask is None or self._mask.shape != (*reset.shape, size):
            self._mask = torch.zeros(*reset.shape, size, dtype=torch.bool)
            reset = torch.ones(reset.shape, dtype=torch.bool)
        n = int(reset.sum())
        fresh = torch.zeros(n, size, dtype=torch.bool)
        if self.dims is not None:
            fresh[:, self.dims] = True
        else:
            k = max(1, round(self.fraction * size))
            fresh.scatter_(1, torch.rand(n, size, generator=self.generator).argsort(-1)[:, :k], True)
        self._mask = self._mask.clone()
        self._mask[reset] = fresh

    def _on_reset(self, mask, tensordict_reset):
        self._draw_mask(mask, tensordict_reset.get(self.observation_key).shape[-1])

    def _perturb_next(self, next_tensordict, active):
        obs = next_tensordict.get(self.observation_key)
        if self._mask is None or self._mask.shape != obs.shape:  # step data without a reset (no env)
            self._draw_mask(torch.ones(active.shape, dtype=torch.bool), obs.shape[-1])
        where = (self._mask & active.unsqueeze(-1)).to(obs.device)
        if where.any():
            next_tensordict.set(self.observation_key, torch.where(where, self._corrupt(obs, active), obs))
        return next_tensordict

    @property
    def affected_dims(self) -> torch.Tensor | None:
        """Bool mask ``[*batch, D]`` of the dimensions corrupted in the current episode (``None`` before a step)."""
        return self._mask

    def _corrupt(self, obs: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _describe(self):
        return f"dims={self.dims if self.dims is not None else f'random {self.fraction:.3g}'}"


class SensorNoise(_SensorPerturbation):
    """Adds IID Gaussian noise ``N(mean, std²)`` (seeded) to the chosen observation dimensions once injected.

    Args:
        mean: noise mean. std: noise standard deviation (>= 0).
        dims: indices, or ``None`` for a random third redrawn at each reset (``fraction``).
        seed: seeds the noise and the drawn dims. observation_key, schedule: as usual.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), SensorNoise(0.0, 0.12, seed=0))
        >>> _ = env.rollout(2)
        >>> env.transform.affected_dims.sum().item()  # a third of 17 dims
        6
    """

    def __init__(self, mean: float = 0.0, std: float = 1.0, **kwargs):
        super().__init__(**kwargs)
        if not (math.isfinite(std) and std >= 0):
            raise ValueError(f"SensorNoise: std must be >= 0, got {std}")
        if not math.isfinite(mean):
            raise ValueError(f"SensorNoise: mean must be finite, got {mean}")
        self.mean, self.std = float(mean), float(std)

    def _corrupt(self, obs, active):
        eps = torch.randn(obs.shape, generator=self.generator, dtype=obs.dtype).to(obs.device)
        return obs + self.magnitude * (self.mean + self.std * eps)

    def _describe(self):
        return f"mean={self.mean}, std={self.std}, {super()._describe()}"


class SensorShutdown(_SensorPerturbation):
    """Zeroes the chosen observation dimensions once injected (a dead sensor).

    With a schedule magnitude ``m`` the reading is ``(1 - m) x``.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), SensorShutdown(dims=[0, 1]))
        >>> env.rollout(3)["next", "observation"][:, :2].abs().sum().item()
        0.0
    """

    def _corrupt(self, obs, active):
        return obs * (1.0 - self.magnitude)


class SensorCalibration(_SensorPerturbation):
    """Multiplies the chosen observation dimensions by a calibration factor once injected.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), SensorCalibration(1.25, seed=0))
        >>> env.rollout(3)["next", "ood_label"].all().item()
        True
    """

    def __init__(self, factor: float, **kwargs):
        super().__init__(**kwargs)
        if not math.isfinite(factor):
            raise ValueError(f"SensorCalibration: factor must be finite, got {factor}")
        self.factor = float(factor)

    def _corrupt(self, obs, active):
        return obs * _scaled_factor(self.factor, self.magnitude)

    def _describe(self):
        return f"factor={self.factor}, {super()._describe()}"


class SensorDrift(_SensorPerturbation):
    """Adds a drift ``t / c`` to the chosen observation dimensions, ``t`` counting perturbed steps from 1.

    Args:
        c: the drift time constant (> 0): after ``c`` perturbed steps the offset reaches 1.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), SensorDrift(50000, seed=0))
        >>> env.rollout(3)["next", "ood_label"].all().item()
        True
    """

    def __init__(self, c: float, **kwargs):
        super().__init__(**kwargs)
        if not (math.isfinite(c) and c > 0):
            raise ValueError(f"SensorDrift: c must be > 0, got {c}")
        self.c = float(c)

    def _corrupt(self, obs, active):
        t = (self._clock - self._onset + 1).clamp_min(0).to(obs)
        return obs + self.magnitude * (t / self.c).unsqueeze(-1)

    def _describe(self):
        return f"c={self.c}, {super()._describe()}"
