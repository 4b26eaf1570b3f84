"""The panel's envs and faults as TorchRL envs: a nominal env per panel env, and each generic fault built for it.

Every fault of :data:`~torchrl_ood.benchmark.panel.FAULTS` is built from the env itself (its action bounds, its
MuJoCo model, the nominal observation spread), so one definition acts in every env. A perturbed env is
``TransformedEnv(nominal, fault, auto_unwrap=False)``: rollouts keep the policy's own action and carry the ground
truth ``("next", "ood_label")`` of the fault's :class:`InjectionSchedule`.

Example:
    >>> from torchrl_ood.benchmark.panel_faults import make_panel_env, perturbed_env
    >>> env = make_panel_env("reacher")
    >>> td = perturbed_env(env, "actuator_gain", seed=0, obs_std=[1.0] * 10, onset=7).rollout(50)
    >>> int(td["next", "ood_label"][:, 0].nonzero()[0])
    7
"""
from __future__ import annotations

from typing import Sequence

import mujoco
import numpy as np
import torch
from torchrl.envs import EnvBase, TransformedEnv

from torchrl_ood.benchmark.panel import get_env, get_fault, onset_range
from torchrl_ood.envs.make import make_nominal
from torchrl_ood.envs.tasks import Task
from torchrl_ood.transforms.perturbations import (
    ActionFactor,
    ActionNoise,
    ActionOffset,
    BodyMassFactor,
    ExternalForce,
    InjectionSchedule,
    PhysicsParameter,
    SensorNoise,
    SensorShutdown,
    mujoco_physics,
)

GRAVITY = 9.81
_HINGE_SLIDE = (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)


def make_panel_env(name: str, horizon: int | None = None, device: str = "cpu") -> EnvBase:
    """The nominal env of panel env ``name`` at its capped horizon, or ``horizon`` when shorter (float32
    ``"observation"`` vector)."""
    spec = get_env(name)
    steps = min(spec.horizon, horizon or spec.horizon)
    return make_nominal(Task(spec.name, spec.env_id, spec.backend, steps), device, **spec.env_kwargs)


def damping_target(model: mujoco.MjModel) -> np.ndarray:
    """``dof_damping`` under the joint-damping fault: hinge / slide dofs × 5 where nonzero, 5 × d0 where zero
    (d0 the median nonzero hinge / slide damping, 1.0 if none); free and ball joints unchanged."""
    damping = model.dof_damping.copy()
    joints = np.isin(model.jnt_type[model.dof_jntid], _HINGE_SLIDE)
    nonzero = damping[joints & (damping > 0)]
    d0 = float(np.median(nonzero)) if nonzero.size else 1.0
    damping[joints] = np.where(damping[joints] > 0, 5.0 * damping[joints], 5.0 * d0)
    return damping


def push_target(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[str, np.ndarray]:
    """``(body, 6-vector force)`` of the push fault: 0.25 × the total weight along the world axis and body with the
    largest centre-of-mass Jacobian row norm (the direction the joints move a body most) in the current state, among
    the named bodies (:class:`ExternalForce` names its body; Ant-v5's leg bodies have no name)."""
    mujoco.mj_forward(model, data)
    jacp = np.zeros((3, model.nv))
    best = (-1.0, 1, 0)
    for body in range(1, model.nbody):
        if not mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body):
            continue
        mujoco.mj_jacBodyCom(model, data, jacp, None, body)
        norms = np.linalg.norm(jacp, axis=1)
        axis = int(norms.argmax())
        if norms[axis] > best[0] + 1e-9:
            best = (float(norms[axis]), body, axis)
    force = np.zeros(6)
    force[best[2]] = 0.25 * GRAVITY * float(model.body_mass.sum())
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, best[1]), force


def build_fault(env: EnvBase, fault: str, schedule: InjectionSchedule, seed: int, obs_std: Sequence[float]):
    """The perturbation transform of ``fault`` for the nominal ``env`` (severities: see ``FAULTS``).

    Sensor faults corrupt one observation dimension drawn from ``seed``; ``obs_std`` is the nominal standard
    deviation of each observation dimension (their offset and noise are in its units).
    """
    get_fault(fault)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    half = ((high - low) / 2).flatten().tolist()
    dim = int(np.random.default_rng([seed, 1]).integers(len(obs_std)))
    if fault == "actuator_gain":
        return ActionFactor(0.4, schedule=schedule)
    if fault == "action_offset":
        return ActionOffset([0.3 * h for h in half], schedule=schedule)
    if fault == "action_noise":
        return ActionNoise([0.3 * h for h in half], seed=seed, schedule=schedule)
    if fault == "sensor_offset":
        return SensorNoise(2.0 * float(obs_std[dim]), 0.0, dims=[dim], seed=seed, schedule=schedule)
    if fault == "sensor_noise":
        return SensorNoise(0.0, float(obs_std[dim]), dims=[dim], seed=seed, schedule=schedule)
    if fault == "sensor_dead":
        return SensorShutdown(dims=[dim], seed=seed, schedule=schedule)
    if fault == "body_mass":
        return BodyMassFactor(2.0, schedule=schedule)
    if fault == "friction":
        return PhysicsParameter("geom_friction", 0.2, index=(slice(None), 0), operation="scale", schedule=schedule)
    model, data = mujoco_physics(env)
    if fault == "joint_damping":
        return PhysicsParameter("dof_damping", damping_target(model), schedule=schedule)
    env.set_seed(seed)
    env.reset()
    body, force = push_target(model, data)
    return ExternalForce(body, force.tolist(), schedule=schedule)


def perturbed_env(env: EnvBase, fault: str, seed: int, obs_std: Sequence[float], onset: int | None = None,
                  horizon: int | None = None) -> EnvBase:
    """``env`` under ``fault``: from a fixed ``onset``, or from an onset drawn with ``seed`` in the onset range
    of episodes of ``horizon`` steps (:func:`~torchrl_ood.benchmark.panel.onset_range`)."""
    if onset is not None:
        schedule = InjectionSchedule(step=onset)
    else:
        low, high = onset_range(horizon)
        schedule = InjectionSchedule(low=low, horizon=high, seed=seed)
    with torch.no_grad():
        return TransformedEnv(env, build_fault(env, fault, schedule, seed, obs_std), auto_unwrap=False)
