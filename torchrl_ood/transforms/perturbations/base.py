"""The base of every perturbation, :class:`ScheduledPerturbation`: per-sub-env clocks, onsets, ground-truth labels.

Each perturbation writes ``("next", "ood_label")`` (bool, ``[*batch, 1]``): ``True`` exactly for the transitions it
affects; reset writes ``False``. Several perturbations on one env OR their labels.
"""
from __future__ import annotations

import warnings

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs.transforms import Transform

from torchrl_ood.transforms.perturbations.schedule import InjectionSchedule, checked_magnitude

__all__ = ["ScheduledPerturbation"]

LABEL_KEY = "ood_label"


def reset_mask(tensordict: TensorDictBase | None, batch_size: torch.Size) -> torch.Tensor:
    """Which sub-envs a reset concerns, as a bool tensor of ``batch_size`` (all of them without a "_reset" entry).

    Example:
        >>> reset_mask(None, torch.Size([2])).tolist()
        [True, True]
    """
    mask = None if tensordict is None else tensordict.get("_reset", None)
    if mask is None:
        return torch.ones(batch_size, dtype=torch.bool)
    mask = mask.to("cpu", torch.bool)
    if mask.ndim > len(batch_size):
        mask = mask.flatten(len(batch_size)).any(-1)
    return mask.reshape(batch_size)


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
        self.schedule = schedule if schedule is not None else InjectionSchedule.always()
        self._init_state()

    def _init_state(self) -> None:
        """Per-env state, fresh in a new transform and in a clone (subclasses extend it)."""
        self._clock: torch.Tensor | None = None  # steps since reset, per sub-env
        self._onset: torch.Tensor | None = None
        self._warned_unperturbed = False
        self._episode: torch.Tensor | None = None
        self._done: torch.Tensor | None = None  # did the sub-env's last step end its episode (done)?

    def reseed(self, seed: int) -> None:
        """Replay from ``seed``: the episode counters restart (onsets are drawn again from episode 0) and every noise
        generator is reseeded. The envs of :func:`torchrl_ood.envs.make_env` call it from ``set_seed``."""
        self._clock = self._onset = self._episode = self._done = None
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
        """The schedule's magnitude (0 nominal, 1 the perturbation as given); setting it sets the schedule's, as
        a domain randomisation does per episode (a schedule shared with other transforms changes for them too)."""
        return self.schedule.magnitude

    @magnitude.setter
    def magnitude(self, value: float) -> None:
        self.schedule.magnitude = checked_magnitude(value)

    # ---- per-sub-env state -------------------------------------------------------------------------------
    def _ensure_state(self, batch_size: torch.Size) -> None:
        if self._clock is not None and self._clock.shape == batch_size:
            return
        self._clock = torch.zeros(batch_size, dtype=torch.int64)
        self._episode = torch.full(batch_size, -1, dtype=torch.int64)
        self._onset = torch.zeros(batch_size, dtype=torch.int64)
        self._done = torch.zeros(batch_size, dtype=torch.bool)
        self._new_episodes(torch.ones(batch_size, dtype=torch.bool))

    def _new_episodes(self, mask: torch.Tensor) -> None:
        # out of place: a clone never shares these tensors
        self._clock = torch.where(mask, 0, self._clock)
        self._done = torch.where(mask, False, self._done)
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
        """Warn (once per transform) when an episode ended (its last step was done) before its onset: it was labelled
        nominal throughout. A reset of an episode that had not ended (``check_env_specs``' short rollout, a user's
        ``env.reset()``) is no such case and does not warn."""
        ended = mask & self._done & (self._episode >= 0) & (self._clock > 0) & (self._clock <= self._onset)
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
            mask = reset_mask(tensordict, batch_size)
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
        done = next_tensordict.get("done", None)
        if done is not None:
            self._done = done.to("cpu", torch.bool).reshape(batch_size)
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

