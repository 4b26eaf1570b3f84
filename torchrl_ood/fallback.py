"""``FallbackPolicy``: hand control to a fallback when the OOD monitor flags a step, and the stock fallbacks.

``OODTransform`` writes ``("next", "ood_flag")``; ``step_mdp`` moves it to the root, so the policy acting at t+1
reads the flag of the transition t -> t+1. :class:`FallbackPolicy` is that policy: per sub-env and per step it
sends the primary's or the fallback's action, and writes ``"fallback_active"`` (bool [*B, 1], the fallback acted)
and ``"fallback_switched"`` (bool [*B, 1], the sub-env changed hands at this step) on every step.

Modes (per sub-env):

- ``"immediate"``: the fallback acts on exactly the flagged steps.
- ``"latch"``: from the ``n``-th consecutive flagged step (``n = 1``: the first flag) until the sub-env's episode
  restarts. With a per-step threshold every nominal episode long enough holds some false alarm (a 0.7 % per-step
  rate flags 99.9 % of 1000-step episodes), so a plain latch hands most nominal episodes over: confirm with
  ``n > 1``, or calibrate per episode.
- ``"hysteresis"``: switch to the fallback on the ``n``-th consecutive flagged step, back to the primary on the
  ``m``-th consecutive clear step (``n = m = 1`` is ``"immediate"``).

Episode restarts are read from the root ``"is_init"`` entry of TorchRL's ``InitTracker`` transform (True on the
first step of an episode, set only for the sub-envs being reset in a partial reset). It is the one signal that is
exact per sub-env in ``env.rollout``, auto-resetting rollouts and collectors alike: the reset ``ood_flag`` is
False but so are most mid-episode flags, and a step counter is not part of every env. Stateful modes (latch,
hysteresis) and stateful fallbacks (:class:`HoldLastAction`) therefore need ``env.append_transform(InitTracker())``
and raise a ``KeyError`` saying so when ``"is_init"`` is missing; ``"immediate"`` with a stateless fallback works
without it.

Why not TorchRL's ``ConditionalPolicySwitch``: it is an env *transform* that, when its condition holds, runs the
other policy and performs extra env steps *inside* ``env.step`` (built for turn-based games). The fallback's steps
would be hidden from the rollout and the collector (never recorded, never in a replay buffer, never counted as
frames), a batched env would need partial steps (batch-unlocked envs only), and it has no per-sub-env latch or
hysteresis state. Switching control is a policy decision, so it belongs in the policy module.

Stock fallbacks, all with an ``action_spec`` (checked against the primary's at construction):

- :class:`NeutralAction` -- zero actuation (zero clamped into the bounds). Sensible where "no command" is safe:
  torque-controlled bodies that come to rest on their own (walkers falling still, arms under gravity
  compensation), or to stop injecting a faulty policy's actions. Wrong for systems that need active
  stabilisation (an inverted pendulum falls).
- :class:`HoldLastAction` -- repeats the action sent just before the switch (per sub-env; the neutral action on an
  episode's first step). Sensible for short glitches (an isolated sensor dropout) in smooth, slowly varying
  tasks; harmful when the held command itself drives the body away (a locomotion gait frozen mid-cycle).
- Any TorchRL policy (a ``TensorDictModule`` writing the action): a conservative controller, a policy trained for
  the perturbed condition, or a human operator's tele-operation module. The most useful choice when one exists.
- :class:`DampingFallback` -- actions opposing the actuated joints' velocities (a viscous brake), clipped to the
  bounds. Sensible for bringing a MuJoCo body to rest (arms, reachers, legged robots after a fault); it does not
  balance anything.

Example:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl.envs import InitTracker
    >>> from torchrl_ood.envs import make_env
    >>> env = make_env("cartpole", seed=0).append_transform(InitTracker())
    >>> primary = TensorDictModule(lambda o: o[..., :1].clamp(-3, 3), in_keys=["observation"], out_keys=["action"])
    >>> policy = FallbackPolicy(primary, NeutralAction(env.action_spec), mode="latch", env=env)
    >>> td = policy(env.reset().set("ood_flag", torch.ones(1, dtype=torch.bool)))
    >>> td["action"], td["fallback_active"]
    (tensor([0.]), tensor([True]))
"""
from __future__ import annotations

from typing import Callable

import mujoco
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv

from torchrl_ood.transforms.ood import OODTransform
from torchrl_ood.transforms.perturbations import mujoco_physics

MODES = ("immediate", "latch", "hysteresis")
_INIT_HINT = "append TorchRL's InitTracker to the env: env.append_transform(InitTracker())"


def _action_spec_of(env: EnvBase, action_key):
    spec = env.full_action_spec[action_key]
    for _ in env.batch_size:  # one sub-env's spec
        spec = spec[0]
    return spec


def _bounds(spec) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension (low, high) of one sub-env's action (±inf where unbounded)."""
    dim = spec.shape[-1]
    space = getattr(spec, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None:
        return torch.full((dim,), -torch.inf), torch.full((dim,), torch.inf)
    return low.reshape(-1, dim)[0].float(), high.reshape(-1, dim)[0].float()


def _spec_mismatch(expected, actual) -> str | None:
    """Why ``actual`` (a fallback's action spec) differs from ``expected`` (the primary's), or None."""
    if expected.shape[-1:] != actual.shape[-1:]:
        return f"action shape {tuple(actual.shape[-1:])} instead of {tuple(expected.shape[-1:])}"
    if expected.dtype != actual.dtype:
        return f"dtype {actual.dtype} instead of {expected.dtype}"
    (lo_e, hi_e), (lo_a, hi_a) = _bounds(expected), _bounds(actual)
    if not (torch.equal(lo_e, lo_a) and torch.equal(hi_e, hi_a)):
        return f"bounds [{lo_a.tolist()}, {hi_a.tolist()}] instead of [{lo_e.tolist()}, {hi_e.tolist()}]"
    return None


class NeutralAction(TensorDictModuleBase):
    """Zero actuation: the action ``0`` clamped into the spec's bounds, for every sub-env (see the module doc).

    Args:
        action_spec: one sub-env's action spec (``env.action_spec`` of an unbatched env).
        action_key: where to write the action.

    Example:
        >>> from torchrl.data import Bounded
        >>> from tensordict import TensorDict
        >>> fb = NeutralAction(Bounded(0.5, 1.0, shape=(2,)))
        >>> fb(TensorDict(batch_size=[3]))["action"][0]
        tensor([0.5000, 0.5000])
    """

    def __init__(self, action_spec, action_key="action"):
        super().__init__()
        self.action_spec = action_spec
        self.action_key = action_key
        self.in_keys, self.out_keys = [], [action_key]
        low, high = _bounds(action_spec)
        self.register_buffer("value", torch.zeros(action_spec.shape[-1], dtype=action_spec.dtype).clamp(low, high)
                             .to(action_spec.dtype))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        value = self.value.to(tensordict.device) if tensordict.device is not None else self.value
        return tensordict.set(self.action_key, value.expand(*tensordict.batch_size, -1).clone())


class HoldLastAction(TensorDictModuleBase):
    """Repeat, per sub-env, the last action sent to the env (the neutral action on an episode's first step).

    The action "sent" is whatever :class:`FallbackPolicy` wrote: it calls :meth:`record` after every step, so
    while the fallback is active the held action stays the one from before the switch. Episode restarts come from
    the root ``"is_init"`` (``InitTracker``).

    Args:
        action_spec: one sub-env's action spec.
        action_key: where to read and write the action.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> hold = HoldLastAction(Bounded(-1.0, 1.0, shape=(1,)))
        >>> _ = hold.record(TensorDict(action=torch.tensor([0.7]), is_init=torch.tensor([True])))
        >>> hold(TensorDict(is_init=torch.tensor([False])))["action"]
        tensor([0.7000])
    """

    def __init__(self, action_spec, action_key="action"):
        super().__init__()
        self.action_spec = action_spec
        self.action_key = action_key
        self.in_keys, self.out_keys = ["is_init"], [action_key]
        self.neutral = NeutralAction(action_spec, action_key)
        self._last: torch.Tensor | None = None

    def reset_state(self) -> None:
        """Forget every held action."""
        self._last = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        neutral = self.neutral(tensordict.empty()).get(self.action_key)
        if self._last is None or self._last.shape != neutral.shape:
            return tensordict.set(self.action_key, neutral)
        is_init = tensordict.get("is_init", None)
        if is_init is None:
            raise KeyError(f"HoldLastAction needs the root 'is_init' entry to know where episodes restart: {_INIT_HINT}")
        fresh = is_init.reshape(tensordict.batch_size).unsqueeze(-1)
        return tensordict.set(self.action_key, torch.where(fresh, neutral, self._last))

    def record(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Remember the action of this step (called by :class:`FallbackPolicy` once the action is final)."""
        self._last = tensordict.get(self.action_key).detach().clone()
        return tensordict


class DampingFallback(TensorDictModuleBase):
    """A viscous brake for MuJoCo bodies: each actuator pushes against the velocity of the joint it drives.

    ``a_i = clip(-gain * h_i * qdot_i, low_i, high_i)`` with ``h_i`` half the actuator's action range, so
    ``gain=1`` saturates at a joint speed of 1 (rad/s or m/s). Keep the gain low: the brake acts once per control
    step, and too strong a brake overshoots and chatters between the bounds (Reacher-v5 does at ``gain=1``; the
    default 0.1 is calm on the suite's bodies). Only joint-transmission actuators are supported
    (every actuator of the suite's bodies); others raise ``ValueError``.

    Where the velocities come from:

    - ``velocity_index=None`` (default): the true joint velocities ``qvel`` read live from the env's MuJoCo data
      (``env.base_env._env.unwrapped.data`` for gymnasium, ``physics.data`` for dm-control, through
      :func:`torchrl_ood.transforms.mujoco_physics`). Needs one unbatched env, the one the policy acts in; it is
      privileged information, unaffected by sensor faults.
    - ``velocity_index=[...]``: the entries of ``"observation"`` holding the actuated joints' velocities, in
      actuator order (InvertedPendulum-v5: ``[2]``; HalfCheetah-v5: ``[11, ..., 16]``). Works in batched and
      parallel envs and sees what the policy sees, sensor faults included.

    Args:
        env: the env (for the action spec and the actuator -> joint map).
        gain: damping gain in half action ranges per unit joint speed.
        velocity_index: observation indices of the joint velocities, or None for MuJoCo's ``qvel``.
        observation_key, action_key: entries read and written.

    Example:
        >>> from torchrl_ood.envs import make_env
        >>> env = make_env("halfcheetah", seed=0)
        >>> brake = DampingFallback(env, gain=2.0)
        >>> brake(env.reset())["action"].shape
        torch.Size([6])
    """

    def __init__(self, env: EnvBase, gain: float = 0.1, velocity_index=None, observation_key="observation",
                 action_key="action"):
        super().__init__()
        self.action_spec = _action_spec_of(env, action_key)
        self.gain = float(gain)
        self.action_key, self.observation_key = action_key, observation_key
        low, high = _bounds(self.action_spec)
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.register_buffer("half_range", torch.where(torch.isfinite(high - low), (high - low) / 2, 1.0))
        if velocity_index is None:
            if env.batch_size:
                raise TypeError(
                    f"DampingFallback without velocity_index needs one MuJoCo env (it reads the joint velocities "
                    f"qvel), but this env has batch size {list(env.batch_size)} ({type(env).__name__}): pass "
                    "velocity_index=[...] (the observation entries of the actuated joints' velocities, e.g. [2] on "
                    "InvertedPendulum-v5), through protect(..., fallback_kwargs={'velocity_index': [...]})")
            model, _ = mujoco_physics(env)  # raises TypeError for non-MuJoCo envs
            if model.nu != low.numel():
                raise ValueError(f"the env has {model.nu} MuJoCo actuators but an action of size {low.numel()}")
            dofs = []
            for i in range(model.nu):
                if model.actuator_trntype[i] != mujoco.mjtTrn.mjTRN_JOINT:
                    raise ValueError(f"actuator {i} does not drive a joint; pass velocity_index= instead")
                dofs.append(int(model.jnt_dofadr[model.actuator_trnid[i, 0]]))
            self._env = env
            self.register_buffer("index", torch.tensor(dofs))
            self.in_keys = []
        else:
            index = torch.as_tensor(velocity_index, dtype=torch.long).reshape(-1)
            if index.numel() != low.numel():
                raise ValueError(f"velocity_index has {index.numel()} entries for an action of size {low.numel()}")
            self._env = None
            self.register_buffer("index", index)
            self.in_keys = [observation_key]
        self.out_keys = [action_key]

    def _velocities(self, tensordict: TensorDictBase) -> torch.Tensor:
        if self._env is None:
            return tensordict.get(self.observation_key)[..., self.index].float()
        _, data = mujoco_physics(self._env)
        qvel = torch.as_tensor(data.qvel, dtype=torch.float32)[self.index]
        return qvel.expand(*tensordict.batch_size, -1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = (-self.gain * self.half_range * self._velocities(tensordict)).clamp(self.low, self.high)
        return tensordict.set(self.action_key, action.to(self.action_spec.dtype))


class FallbackPolicy(TensorDictModuleBase):
    """Send, per sub-env and step, the primary's or the fallback's action from the root ``ood_flag``.

    See the module docstring for the modes, the episode-restart signal and the stock fallbacks. The primary runs
    on every step (its other outputs, e.g. recurrent state, stay in the tensordict); the fallback runs on the
    steps where at least one sub-env uses it, and only the action entry is taken from it.

    Args:
        primary: the policy to protect (a TorchRL policy module writing ``action_key``).
        fallback: the policy that takes over (a stock fallback or any TorchRL policy).
        mode: ``"immediate"``, ``"latch"`` or ``"hysteresis"``.
        n: latch and hysteresis: consecutive flagged steps before switching to the fallback.
        m: hysteresis: consecutive clear steps before switching back.
        on_switch: called with the step's tensordict whenever a sub-env switches (either way); the tensordict
            holds ``"fallback_active"`` and ``"fallback_switched"`` (which sub-envs switched).
        flag_key: the root entry holding the OOD flag.
        action_key: the action entry.
        action_spec: one sub-env's action spec of the primary; or give ``env``.
        env: the env the policy acts in. Its action spec is the primary's, and both policies are probed once on
            ``env.fake_tensordict()`` so that a fallback writing a differently shaped, typed or out-of-bounds
            action fails here rather than mid-rollout.

    Raises:
        ValueError: unknown mode, ``n``/``m`` < 1, or a fallback whose action spec (or probed action) does not
            match the primary's.
        TypeError: neither ``action_spec`` nor ``env`` given.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.data import Bounded
        >>> spec = Bounded(-1.0, 1.0, shape=(1,))
        >>> primary = TensorDictModule(lambda o: o.clamp(-1, 1), in_keys=["observation"], out_keys=["action"])
        >>> policy = FallbackPolicy(primary, NeutralAction(spec), mode="hysteresis", n=2, m=1, action_spec=spec)
        >>> step = lambda flag: TensorDict(observation=torch.ones(1), ood_flag=torch.tensor([flag]),
        ...                                is_init=torch.tensor([False]))
        >>> [policy(step(flag))["fallback_active"].item() for flag in (True, True, False)]
        [False, True, False]
    """

    def __init__(self, primary, fallback, mode: str = "immediate", n: int = 1, m: int = 1,
                 on_switch: Callable[[TensorDictBase], None] | None = None, flag_key="ood_flag",
                 action_key="action", action_spec=None, env: EnvBase | None = None):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if n < 1 or m < 1:
            raise ValueError(f"n and m must be >= 1, got n={n}, m={m}")
        if action_spec is None and env is None:
            raise TypeError("FallbackPolicy needs the primary's action spec: pass action_spec= or env=")
        self.primary, self.fallback = primary, fallback
        self.mode, self.n, self.m = mode, int(n), int(m)
        self.on_switch = on_switch
        self.flag_key, self.action_key = flag_key, action_key
        self.action_spec = action_spec if action_spec is not None else _action_spec_of(env, action_key)
        fb_spec = getattr(fallback, "action_spec", None)
        if fb_spec is not None:
            why = _spec_mismatch(self.action_spec, fb_spec)
            if why is not None:
                raise ValueError(f"the fallback's action spec differs from the primary's: {why}")
        keys = [flag_key, "is_init"]
        for part in (primary, fallback):
            keys += [k for k in getattr(part, "in_keys", []) if k not in keys]
        self.in_keys = keys
        self.out_keys = list(dict.fromkeys([*getattr(primary, "out_keys", [action_key]), action_key,
                                            "fallback_active", "fallback_switched"]))
        self._active: torch.Tensor | None = None  # [*B] bool: the fallback acted at the last step
        self._run: torch.Tensor | None = None  # [*B] long: consecutive flagged (or, when active, clear) steps
        if env is not None:
            self._probe(env)

    @property
    def stateful(self) -> bool:
        """Whether switching depends on earlier steps (latch / hysteresis or a fallback with memory)."""
        return self.mode != "immediate" or hasattr(self.fallback, "record")

    def reset_state(self) -> None:
        """Forget every sub-env's switching state (and the fallback's memory)."""
        self._active = self._run = None
        if hasattr(self.fallback, "reset_state"):
            self.fallback.reset_state()

    def _probe(self, env: EnvBase) -> None:
        fake = env.fake_tensordict().exclude("next")
        expected = env.full_action_spec[self.action_key]
        for name, part in (("primary", self.primary), ("fallback", self.fallback)):
            with torch.no_grad():
                action = part(fake.clone()).get(self.action_key, None)
            if action is None:
                raise ValueError(f"the {name} policy wrote no {self.action_key!r} entry")
            if action.shape != expected.shape or action.dtype != expected.dtype:
                raise ValueError(f"the {name} policy's action has shape {tuple(action.shape)} / {action.dtype}, the "
                                 f"env's action spec {tuple(expected.shape)} / {expected.dtype}")
            if name == "fallback" and not expected.is_in(action):
                raise ValueError(f"the fallback's action {action.tolist()} lies outside the env's action bounds")
        self.reset_state()

    def _switching(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        batch = tensordict.batch_size
        flag = tensordict.get(self.flag_key, None)
        if flag is None:
            raise KeyError(f"FallbackPolicy reads the root {self.flag_key!r} entry, which is missing: append "
                           "OODTransform(detector) to the env (outermost)")
        flag = flag.reshape(batch).bool()
        if self._active is None or self._active.shape != batch:
            self._active = torch.zeros(batch, dtype=torch.bool, device=flag.device)
            self._run = torch.zeros(batch, dtype=torch.long, device=flag.device)
        is_init = tensordict.get("is_init", None)
        if is_init is not None:
            fresh = is_init.reshape(batch)
            self._active = self._active & ~fresh
            self._run = torch.where(fresh, 0, self._run)
        elif self.stateful:
            raise KeyError(f"FallbackPolicy(mode={self.mode!r}) with a {type(self.fallback).__name__} fallback keeps "
                           f"per-episode state and needs the root 'is_init' entry: {_INIT_HINT}")
        before = self._active
        if self.mode == "immediate":
            active = flag
        elif self.mode == "latch":
            self._run = torch.where(flag & ~before, self._run + 1, 0)
            active = before | (self._run >= self.n)
        else:
            # count the run that could flip the state: flags while on the primary, clear steps while on the fallback
            toward = torch.where(before, ~flag, flag)
            self._run = torch.where(toward, self._run + 1, 0)
            flip = self._run >= torch.where(before, self.m, self.n)
            active = before ^ flip
            self._run = torch.where(flip, 0, self._run)
        self._active = active
        return active, active != before

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        active, switched = self._switching(tensordict)
        tensordict = self.primary(tensordict)
        if active.any():
            fb_action = self.fallback(tensordict.copy()).get(self.action_key)
            action = tensordict.get(self.action_key)
            tensordict.set(self.action_key, torch.where(active.unsqueeze(-1), fb_action.to(action.dtype), action))
        if hasattr(self.fallback, "record"):
            self.fallback.record(tensordict)
        tensordict.set("fallback_active", active.unsqueeze(-1))
        tensordict.set("fallback_switched", switched.unsqueeze(-1))
        if self.on_switch is not None and switched.any():
            self.on_switch(tensordict)
        return tensordict


FALLBACKS = ("neutral", "hold", "damping")


def make_fallback(name: str, env: EnvBase, **kwargs) -> TensorDictModuleBase:
    """A stock fallback by name for ``env``: ``"neutral"``, ``"hold"`` or ``"damping"`` (kwargs go to its class).

    Example:
        >>> from torchrl_ood.envs import make_env
        >>> type(make_fallback("damping", make_env("cartpole"), gain=2.0)).__name__
        'DampingFallback'
    """
    if name == "damping":
        return DampingFallback(env, **kwargs)
    if name in ("neutral", "hold"):
        cls = NeutralAction if name == "neutral" else HoldLastAction
        return cls(_action_spec_of(env, kwargs.pop("action_key", "action")), **kwargs)
    raise ValueError(f"unknown fallback {name!r}; stock fallbacks: {', '.join(FALLBACKS)} (or pass a policy module)")


def protect(env: EnvBase, detector, policy, fallback=None, mode: str = "latch",
            fallback_kwargs: dict | None = None, **kwargs):
    """Monitor ``env`` with ``detector`` and guard ``policy``: returns ``(monitored_env, FallbackPolicy)``.

    Wraps ``env`` in a new outer layer ``TransformedEnv(env, Compose(OODTransform(detector), InitTracker()),
    auto_unwrap=False)``, whatever ``env`` is (a base env, a batched env, a ``TransformedEnv`` holding action
    perturbations or observation transforms): the monitor then sees the observations ``env`` returns and the
    action the policy wrote, as in the nominal data it was fitted on, never an action already changed by a
    transform inside ``env``. ``fallback`` is a stock name (:func:`make_fallback`), a policy
    module, a callable ``env -> module``, or None for *shadow mode*: the fallback is the policy itself, so actions
    are unchanged and ``fallback_active`` says when a fallback would have acted. ``fallback_kwargs`` go to the
    stock fallback's class (``{"gain": 0.2, "velocity_index": [2]}`` for ``"damping"``; a batched env needs
    ``velocity_index``), ``kwargs`` to :class:`FallbackPolicy` (``n``, ``m``, ``on_switch``, ...).

    Example:
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_ood import PEDM
        >>> from torchrl_ood.envs import make_env
        >>> policy = TensorDictModule(lambda o: -o[..., 1:2].clamp(-3, 3), in_keys=["observation"], out_keys=["action"])
        >>> data = make_env("cartpole", seed=0).rollout(100, policy, break_when_any_done=False)
        >>> data = data.unsqueeze(0).expand(2, -1).clone()
        >>> detector = PEDM.fit(data, hidden=(16,), max_epochs=2, progress=False).calibrate(data)
        >>> env, guarded = protect(make_env("cartpole", "force", seed=1), detector, policy, "damping")
        >>> env.rollout(50, guarded, break_when_any_done=False)["fallback_active"].shape
        torch.Size([50, 1])
    """
    env = TransformedEnv(env, Compose(OODTransform(detector), InitTracker()), auto_unwrap=False)
    if fallback_kwargs and not isinstance(fallback, str):
        raise TypeError(f"fallback_kwargs configure a stock fallback given by name ({', '.join(FALLBACKS)}); "
                        f"got fallback={fallback!r}: build that module with its options yourself")
    if fallback is None:
        fallback = policy
    elif isinstance(fallback, str):
        fallback = make_fallback(fallback, env, **(fallback_kwargs or {}))
    elif not isinstance(fallback, TensorDictModuleBase) and callable(fallback):
        fallback = fallback(env)
    return env, FallbackPolicy(policy, fallback, mode=mode, env=env, **kwargs)
