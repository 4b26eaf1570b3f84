"""Physics perturbations: :class:`BodyMassFactor`, :class:`ExternalForce`, :class:`PhysicsParameter`, on the base
:class:`PhysicsPerturbation`; :func:`mujoco_physics` finds the MuJoCo model / data under a TorchRL env.

They edit the MuJoCo model / data of one GymEnv or DMControlEnv. The workers of a ``ParallelEnv`` hold pickled
copies of their env, so put a physics perturbation inside each worker's env factory (``ParallelEnv(2, lambda:
TransformedEnv(make_base(), BodyMassFactor(1.5)))``); appending one to a batched env raises an error that says so.

Example:
    >>> from torchrl.envs import GymEnv, TransformedEnv
    >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), ExternalForce("ffoot", (-15, 0, 0, 0, 0, 0)))
    >>> env.rollout(3)["next", "ood_label"].all().item()
    True
"""
from __future__ import annotations

import difflib
import math
from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase

from torchrl_ood.transforms.perturbations.base import ScheduledPerturbation, reset_mask
from torchrl_ood.transforms.perturbations.schedule import InjectionSchedule, scaled_factor

__all__ = ["PhysicsPerturbation", "BodyMassFactor", "ExternalForce", "PhysicsParameter", "mujoco_physics"]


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


class PhysicsPerturbation(ScheduledPerturbation):
    """Base of the physics perturbations: binds to one MuJoCo env when appended; restores the nominal values before
    every reset.

    Subclasses fill four hooks, with ``self._model`` / ``self._data`` bound: ``_validate()`` once at binding
    (resolve names, keep nominal copies), ``_engage()`` at the onset, ``_each_step()`` before every perturbed
    transition, ``_restore()`` before the reset that follows.

    Example:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> class DoubleGravity(PhysicsPerturbation):
        ...     def _validate(self):
        ...         self._nominal = self._model.opt.gravity.copy()
        ...     def _engage(self):
        ...         self._model.opt.gravity[:] = 2 * self._nominal
        ...     def _restore(self):
        ...         self._model.opt.gravity[:] = self._nominal
        >>> env = TransformedEnv(GymEnv("HalfCheetah-v5"), DoubleGravity(schedule=InjectionSchedule(step=1)))
        >>> _ = env.rollout(2)
        >>> round(float(mujoco_physics(env)[0].opt.gravity[2]), 2)
        -19.62
    """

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
        if self._applied and reset_mask(tensordict, torch.Size([])).any():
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

    def write_nominal(self, model: mujoco.MjModel | None, data: mujoco.MjData | None) -> None:
        """Write this perturbation's nominal values into another ``(model, data)`` of the same MuJoCo model, e.g. the
        unperturbed copy of :mod:`torchrl_ood.oracle`; either may be ``None`` (leave it alone). Nothing to write
        before the perturbation is bound."""
        raise NotImplementedError(f"{type(self).__name__} has no nominal values to write into a copy")


class _ModelFieldPerturbation(PhysicsPerturbation):
    """Edits model arrays at the onset (then recomputes derived constants); restores copies at reset."""

    def _snapshot(self, fields: Sequence[str]) -> None:
        fields = list(fields) + [f for f in _DERIVED_FIELDS if hasattr(self._model, f)]
        self._nominal = {f: _resolve_field(self._model, f).copy() for f in dict.fromkeys(fields)}

    def _restore(self) -> None:
        self.write_nominal(self._model, self._data)
        mujoco.mj_forward(self._model, self._data)

    def write_nominal(self, model: mujoco.MjModel | None, data: mujoco.MjData | None) -> None:
        if model is None:
            return
        for f, value in getattr(self, "_nominal", {}).items():
            np.copyto(_resolve_field(model, f), value)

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
        f = scaled_factor(self.factor, self.magnitude)
        self._model.body_mass[self._ids] *= f
        self._model.body_inertia[self._ids] *= f
        self._recompute()

    def _describe(self):
        return f"factor={self.factor}, bodies={self.bodies or 'all'}"


class ExternalForce(PhysicsPerturbation):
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
        self.write_nominal(self._model, self._data)

    def write_nominal(self, model: mujoco.MjModel | None, data: mujoco.MjData | None) -> None:
        if self._model is not None and data is not None:
            data.xfrc_applied[self._id] = self._nominal_row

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

    def write_nominal(self, model: mujoco.MjModel | None, data: mujoco.MjData | None) -> None:
        if model is not None and self._model is not None and self._scalar:
            *path, last = self.field.split(".")
            obj = model
            for part in path:
                obj = getattr(obj, part)
            setattr(obj, last, self._nominal_scalar)
        super().write_nominal(model, data)

    def _describe(self):
        return f"field={self.field!r}, value={self.value.tolist()}, index={self.index!r}, op={self.operation!r}"
