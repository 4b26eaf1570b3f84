"""The visibility oracle: how much a fault changes the next state, as the simulator itself says.

At every step of a perturbed rollout the full MuJoCo state of the perturbed env (``mj_getState`` with
``mjSTATE_INTEGRATION``: time, qpos, qvel, act, warm-start, ctrl, applied forces, mocap, equality flags, user data,
plugin state) is saved *before* the step and restored into a separate **nominal copy** of the same env stack (the
same base env and observation transforms, the perturbations left out, the model's fields at their nominal
values and the perturbations' external forces removed). The copy takes the *policy's* action (an action
perturbation changes what the perturbed env receives, not what the policy chose) and its next observation is the
counterfactual ``s'_nominal``. The **effect** of the fault on the step is ``s'_perturbed - s'_nominal``, per
observation dimension; for a sensor fault it is the corruption itself (the copy reads the true state).

Units. :func:`step_change_spread` gives the default yardstick ``sigma_d``: the standard deviation, per dimension,
of the step change ``s' - s`` on nominal episodes of the same policy (the residual of the trivial model
``s' = s``: conservative, a learnt model's residual is smaller). :func:`linear_residual_spread` gives the residual
standard deviation of a least-squares linear model ``s' - s ~ [s, a, 1]`` fitted on the same data (cheap, closer to
what a dynamics model achieves), and :func:`residual_spread` a fitted PEDM's residual standard deviation. A step's **scaled effect** is ``max_d |effect_d| / sigma_d``
(``reduce="max"``, the default: the most visible dimension) or the root mean square over dimensions
(``reduce="rms"``, the scale of PEDM's per-step score). An episode's **visibility** is the share of its post-onset
steps (``("next", "ood_label")`` True) whose scaled effect exceeds 1: a step below 1 changes the next state by less
than nominal transitions vary, so no transition-based detector can be asked to find it.

Supported envs: a single gymnasium-MuJoCo ``GymEnv`` or a ``DMControlEnv`` under any ``TransformedEnv`` layers
(:func:`torchrl_ood.envs.make_env`'s envs, or a user's nest ``TransformedEnv(base, perturbation)``).
``ARStateNoise`` (it edits the state between steps) is not supported.

Example:
    >>> from torchrl_ood.envs import make_env
    >>> env = make_env("reacher", "force", "severe", seed=0, injection=5)
    >>> run = oracle_rollout(env, None, 10)          # None: random actions
    >>> run.effect.shape, bool(run.effect[:5].abs().max() == 0), bool(run.effect[5:].abs().max() > 0)
    (torch.Size([10, 10]), True, True)
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, DMControlEnv, EnvBase, GymEnv, TransformedEnv
from torchrl.envs.utils import step_mdp

from torchrl_ood.detectors.pedm import PEDM
from torchrl_ood.data import TransitionKeys, read_transitions
from torchrl_ood.transforms.perturbations import PhysicsPerturbation, ScheduledPerturbation, mujoco_physics
from torchrl_ood.transforms.perturbations.ar_noise import ARStateNoise

__all__ = ["OracleRollout", "nominal_copy", "oracle_rollout", "step_change_spread", "linear_residual_spread",
           "residual_spread", "scenario_visibility"]

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
_SUPPORTED = "a gymnasium-MuJoCo GymEnv or a DMControlEnv (under any TransformedEnv layers, not batched)"


@dataclass
class OracleRollout:
    """One perturbed episode with its nominal counterfactual, step by step (``T`` steps, ``D`` observation dims).

    Attributes:
        observation: ``s_t`` of the perturbed env, ``[T, D]``.
        next_observation: ``s_{t+1}`` of the perturbed env, ``[T, D]``.
        counterfactual: the nominal copy's ``s_{t+1}`` from the same state and the policy's action, ``[T, D]``.
        label: the ground truth ``("next", "ood_label")``, ``[T]`` bool (all False without a perturbation).

    Example:
        >>> run = OracleRollout(torch.zeros(2, 1), torch.tensor([[0.0], [2.0]]), torch.zeros(2, 1),
        ...                     torch.tensor([False, True]))
        >>> run.scaled_effect(torch.ones(1)).tolist(), run.visibility(torch.ones(1))
        ([0.0, 2.0], 1.0)
    """

    observation: torch.Tensor
    next_observation: torch.Tensor
    counterfactual: torch.Tensor
    label: torch.Tensor

    @property
    def effect(self) -> torch.Tensor:
        """``s'_perturbed - s'_nominal`` per step and dimension, float64 ``[T, D]``."""
        return self.next_observation.double() - self.counterfactual.double()

    def scaled_effect(self, spread: torch.Tensor, reduce: str = "max", min_spread: float = 1e-6) -> torch.Tensor:
        """The effect per step in units of ``spread`` (per dimension, floored at ``min_spread``), reduced over the
        dimensions by ``"max"`` (of ``|effect_d| / spread_d``) or ``"rms"``: float64 ``[T]``."""
        scaled = self.effect.abs() / torch.as_tensor(spread, dtype=torch.float64).clamp_min(min_spread)
        if reduce == "max":
            return scaled.amax(-1)
        if reduce == "rms":
            return scaled.square().mean(-1).sqrt()
        raise ValueError(f"reduce must be 'max' or 'rms', got {reduce!r}")

    def visibility(self, spread: torch.Tensor, reduce: str = "max") -> float:
        """Share of the post-onset steps whose scaled effect exceeds 1 (NaN without a post-onset step)."""
        after = self.scaled_effect(spread, reduce)[self.label]
        return float((after > 1).double().mean()) if after.numel() else math.nan


def _layers(env: EnvBase) -> tuple[list[TransformedEnv], EnvBase]:
    """The TransformedEnv layers from the outermost down, and the base env under them."""
    layers = []
    while isinstance(env, TransformedEnv):
        layers.append(env)
        env = env.base_env
    return layers, env


def _transforms(layer: TransformedEnv) -> list:
    t = layer.transform
    return list(t.transforms) if isinstance(t, Compose) else [t]


def _perturbations(env: EnvBase) -> list[ScheduledPerturbation]:
    out = []
    for layer in _layers(env)[0]:
        for t in _transforms(layer):
            out += [s for s in ([t] + (list(t.transforms) if isinstance(t, Compose) else []))
                    if isinstance(s, ScheduledPerturbation)]
    return out


def _without_perturbations(transform):
    if isinstance(transform, ScheduledPerturbation):
        return None
    if isinstance(transform, Compose):
        kept = [c for c in (_without_perturbations(t) for t in transform.transforms) if c is not None]
        return Compose(*kept)
    return transform.clone()


def nominal_copy(env: EnvBase) -> EnvBase:
    """A new env of the same stack as ``env``, its perturbations left out: the same base env (built again from its
    constructor arguments) and clones of every other transform, layer by layer.

    Raises ``ValueError`` for envs without MuJoCo physics (supported: a GymEnv or a DMControlEnv).

    Example:
        >>> from torchrl_ood.envs import make_env
        >>> nominal_copy(make_env("cartpole", "action_factor", "severe", seed=0)).rollout(3).batch_size
        torch.Size([3])
    """
    layers, base = _layers(env)
    if not isinstance(base, (GymEnv, DMControlEnv)):
        raise ValueError(f"the visibility oracle needs {_SUPPORTED}, got {type(base).__name__}")
    try:
        mujoco_physics(base)
    except TypeError as err:
        raise ValueError(f"the visibility oracle needs {_SUPPORTED}: {err}") from None
    for p in _perturbations(env):
        if isinstance(p, ARStateNoise):
            raise ValueError("ARStateNoise edits the state between steps: the visibility oracle does not support it")
    kwargs = {"device": base.device, **base._constructor_kwargs}
    copy = type(base)(**kwargs)
    for layer in reversed(layers):
        copy = TransformedEnv(copy, _without_perturbations(layer.transform), auto_unwrap=False)
    return copy


def _model_arrays(model: mujoco.MjModel) -> list[str]:
    return [n for n in dir(model) if not n.startswith("_") and isinstance(getattr(model, n, None), np.ndarray)]


def _sync_model(source: mujoco.MjModel, target: mujoco.MjModel, perturbations) -> None:
    """``target`` := ``source`` (what the episode's reset randomised, e.g. dm-control reacher's target), then every
    physics perturbation's fields at their nominal values."""
    for name in _model_arrays(source):
        dst = getattr(target, name)
        if dst.flags.writeable:
            np.copyto(dst, getattr(source, name))
    for name in dir(source.opt):
        value = getattr(source.opt, name)
        if name.startswith("_") or callable(value):
            continue
        if isinstance(value, np.ndarray):
            np.copyto(getattr(target.opt, name), value)
        else:
            setattr(target.opt, name, value)
    for p in perturbations:
        p.write_nominal(target, None)


def _restore(state: np.ndarray, model, data, perturbations) -> None:
    mujoco.mj_setState(model, data, state, _STATE)
    for p in perturbations:
        p.write_nominal(None, data)  # external forces back to their nominal rows
    mujoco.mj_forward(model, data)  # the derived quantities dm-control's step expects (it starts with mj_step2)


def oracle_rollout(env: EnvBase, policy: Callable | None, steps: int, *, nominal: EnvBase | None = None,
                   reset: TensorDictBase | None = None) -> OracleRollout:
    """Roll one episode of ``env`` (at most ``steps`` steps, until done) with ``policy`` and the nominal
    counterfactual of every step (see the module docstring).

    Args:
        env: a perturbed env (``make_env(task, scenario, ...)`` or ``TransformedEnv(base, perturbation)``) or a
            nominal one (every effect is then 0).
        policy: reads the root ``"observation"``, writes ``"action"``; ``None`` draws random actions.
        steps: the most steps to take.
        nominal: the nominal copy to reuse across episodes (default: :func:`nominal_copy` of ``env``).
        reset: the output of ``env.reset()`` when the caller has already reset it.

    Example:
        >>> from torchrl_ood.envs import make_env
        >>> run = oracle_rollout(make_env("cartpole", seed=0), None, 5)
        >>> run.effect.abs().max().item()
        0.0
    """
    nominal = nominal_copy(env) if nominal is None else nominal
    physics = [p for p in _perturbations(env) if isinstance(p, PhysicsPerturbation)]
    model, data = mujoco_physics(env)
    nominal_model, nominal_data = mujoco_physics(nominal)
    td = env.reset() if reset is None else reset
    ntd = nominal.reset()
    _sync_model(model, nominal_model, physics)
    state = np.empty(mujoco.mj_stateSize(model, _STATE))
    rows = {"observation": [], "next": [], "counterfactual": [], "label": []}
    for _ in range(steps):
        td = env.rand_action(td) if policy is None else policy(td)
        action = td["action"].clone()
        mujoco.mj_getState(model, data, state, _STATE)
        out = env.step(td)
        _restore(state, nominal_model, nominal_data, physics)
        nout = nominal.step(ntd.set("action", action))
        rows["observation"].append(out["observation"])
        rows["next"].append(out["next", "observation"])
        rows["counterfactual"].append(nout["next", "observation"])
        rows["label"].append(out["next"].get("ood_label", torch.zeros(1, dtype=torch.bool)).reshape(()))
        if bool(out["next", "done"].any()):
            break
        td, ntd = step_mdp(out), step_mdp(nout)
    stacked = {k: torch.stack(v) for k, v in rows.items()}
    return OracleRollout(stacked["observation"], stacked["next"], stacked["counterfactual"], stacked["label"])


def step_change_spread(episodes: TensorDictBase | Sequence[TensorDictBase],
                       keys: TransitionKeys | None = None) -> torch.Tensor:
    """Per-dimension standard deviation of the step change ``s' - s`` over nominal transitions: the oracle's default
    unit (the typical nominal step change), float64 ``[D]``.

    Example:
        >>> from tensordict import TensorDict
        >>> obs = torch.tensor([[0.0], [1.0], [3.0]])
        >>> td = TensorDict({"observation": obs[:2], "action": torch.zeros(2, 1),
        ...                  "next": {"observation": obs[1:]}}, [2])
        >>> step_change_spread(td).tolist()  # changes 1 and 2
        [0.7071067811865476]
    """
    keys = keys or TransitionKeys()
    parts = [episodes] if isinstance(episodes, TensorDictBase) else list(episodes)
    deltas = []
    for td in parts:
        t = read_transitions(td.reshape(-1), keys)
        deltas.append((t.next_observation.double() - t.observation.double()).reshape(-1, t.observation.shape[-1]))
    return torch.cat(deltas).std(0)


def _deltas(episodes, keys: TransitionKeys | None = None):
    parts = [episodes] if isinstance(episodes, TensorDictBase) else list(episodes)
    ts = [read_transitions(td.reshape(-1), keys or TransitionKeys()) for td in parts]
    return (torch.cat([t.observation for t in ts]).double(), torch.cat([t.action for t in ts]).double(),
            torch.cat([t.next_observation - t.observation for t in ts]).double())


def linear_residual_spread(episodes: TensorDictBase | Sequence[TensorDictBase], ridge: float = 1e-6,
                           keys: TransitionKeys | None = None) -> torch.Tensor:
    """Per-dimension standard deviation of the residual of a ridge least-squares linear model of the step change,
    ``s' - s ~ W [s, a, 1]``, fitted and evaluated on the nominal transitions ``episodes``: float64 ``[D]``.

    Example:
        >>> from torchrl_ood.envs import make_env
        >>> data = make_env("cartpole", seed=0).rollout(30, break_when_any_done=False)
        >>> bool((linear_residual_spread(data) <= step_change_spread(data) + 1e-9).all())
        True
    """
    obs, action, delta = _deltas(episodes, keys)
    x = torch.cat([obs, action, torch.ones(len(obs), 1, dtype=obs.dtype)], -1)
    weights = torch.linalg.solve(x.T @ x + ridge * torch.eye(x.shape[-1], dtype=x.dtype), x.T @ delta)
    return (delta - x @ weights).std(0)


def residual_spread(detector: PEDM, episodes: TensorDictBase | Sequence[TensorDictBase]) -> torch.Tensor:
    """Per-dimension standard deviation of a fitted PEDM's residual ``s' - s - predicted change`` (members'
    mean prediction) over nominal transitions, float64 ``[D]``: the oracle's unit in the model's own terms.

    Example:
        >>> from torchrl_ood.envs import make_env
        >>> data = torch.stack([make_env("cartpole", seed=s).rollout(20, break_when_any_done=False) for s in (0, 1)])
        >>> pedm = PEDM.fit(data, hidden=(8,), max_epochs=1, particles=4, progress=False)
        >>> residual_spread(pedm, data).shape
        torch.Size([4])
    """
    parts = [episodes] if isinstance(episodes, TensorDictBase) else list(episodes)
    residuals = []
    with torch.no_grad():
        for td in parts:
            t = read_transitions(td.reshape(-1), detector.keys)
            mean, _ = detector.predict_delta(t)
            predicted = detector.delta_mean + detector.delta_std * mean.mean(0)
            residuals.append((t.next_observation - t.observation - predicted).double())
    return torch.cat(residuals).std(0)


def scenario_visibility(runs: Sequence[OracleRollout], spread: torch.Tensor, reduce: str = "max") -> dict:
    """Summary of a scenario's episodes: ``visibility`` (median over episodes of the share of post-onset steps whose
    scaled effect exceeds 1), ``scaled_effect`` (median over episodes of the median post-onset scaled effect),
    ``pre_onset_max`` (largest scaled effect before any onset: 0 for a correct oracle), and ``episodes`` (the
    per-episode visibilities). NaN where no episode reached its onset.

    Example:
        >>> run = OracleRollout(torch.zeros(3, 1), torch.tensor([[0.0], [0.5], [2.0]]), torch.zeros(3, 1),
        ...                     torch.tensor([False, True, True]))
        >>> scenario_visibility([run], torch.ones(1))["visibility"]
        0.5
    """
    shares, medians, pre = [], [], 0.0
    for run in runs:
        scaled = run.scaled_effect(spread, reduce)
        shares.append(run.visibility(spread, reduce))
        after = scaled[run.label]
        medians.append(float(np.median(after.numpy())) if after.numel() else math.nan)
        if (~run.label).any():
            pre = max(pre, float(scaled[~run.label].max()))
    return {"visibility": _nanmedian(shares), "scaled_effect": _nanmedian(medians), "pre_onset_max": pre,
            "episodes": shares}


def _nanmedian(values: Sequence[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.median(finite)) if finite else math.nan
