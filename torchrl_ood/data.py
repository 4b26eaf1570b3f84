"""Transitions (s, a, s') read from TorchRL tensordicts, validated, and split by episode.

A detector is fitted on a TensorDict holding ``"observation"``, ``"action"`` and ``("next", "observation")``
(names configurable) with batch shape [N] (e.g. a replay-buffer sample or a collector batch) or
[episodes, T] (e.g. stacked ``env.rollout`` outputs). Episodes are found from the collector's
``("collector", "traj_ids")`` when present, else from the rows and the ``("next", "done")`` flags.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_ood.data import TransitionKeys, read_transitions
    >>> td = TensorDict({"observation": torch.zeros(4, 10, 3), "action": torch.zeros(4, 10, 1),
    ...                  "next": {"observation": torch.ones(4, 10, 3)}}, batch_size=[4, 10])
    >>> t = read_transitions(td, TransitionKeys())
    >>> t.observation.shape, t.episode.unique().numel()
    (torch.Size([40, 3]), 4)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey


def as_key(key: NestedKey | Sequence[str]) -> NestedKey:
    """Normalise a key read back from JSON (lists) to TorchRL's form (str or tuple of str)."""
    if isinstance(key, str):
        return key
    key = tuple(key)
    return key[0] if len(key) == 1 else key


@dataclass(frozen=True)
class TransitionKeys:
    """Where a tensordict holds s, a and s' (TorchRL's defaults).

    Example:
        >>> from torchrl_ood.data import TransitionKeys
        >>> TransitionKeys(observation="state").as_dict()
        {'observation': 'state', 'action': 'action', 'next_observation': ('next', 'observation')}
    """

    observation: NestedKey = "observation"
    action: NestedKey = "action"
    next_observation: NestedKey = ("next", "observation")

    def __post_init__(self):
        for field in ("observation", "action", "next_observation"):
            object.__setattr__(self, field, as_key(getattr(self, field)))

    def as_dict(self) -> dict:
        return {"observation": self.observation, "action": self.action, "next_observation": self.next_observation}


class Transitions(NamedTuple):
    """Flat float32 transitions: observation [N, Ds], action [N, Da], next_observation [N, Ds], episode [N].

    Example:
        >>> import torch
        >>> from torchrl_ood.data import Transitions
        >>> data = Transitions(torch.zeros(4, 3), torch.zeros(4, 1), torch.ones(4, 3), torch.tensor([0, 0, 1, 1]))
        >>> len(data), data.all_finite(), len(data.select(data.episode == 1))
        (4, True, 2)
    """

    observation: torch.Tensor
    action: torch.Tensor
    next_observation: torch.Tensor
    episode: torch.Tensor

    def __len__(self) -> int:
        return self.observation.shape[0]

    def select(self, index: torch.Tensor) -> "Transitions":
        return Transitions(*(t[index] for t in self))

    def all_finite(self) -> bool:
        """True when s, a and s' hold no NaN or Inf (the cheap check before :meth:`finite_mask`)."""
        return bool(torch.cat([self.observation, self.action, self.next_observation], -1).isfinite().all())

    def finite_mask(self) -> torch.Tensor:
        """True for transitions whose s, a and s' are all finite."""
        return torch.isfinite(torch.cat([self.observation, self.action, self.next_observation], -1)).all(-1)


def episode_ids(td: TensorDictBase) -> torch.Tensor:
    """One integer per transition naming its episode, shape ``td.batch_size``."""
    if ("collector", "traj_ids") in td.keys(True):
        return td.get(("collector", "traj_ids")).long()
    shape = td.batch_size
    if len(shape) == 0 or shape.numel() == 0:
        return torch.zeros(shape, dtype=torch.long)
    done = td.get(("next", "done"), None)
    length = shape[-1]
    ends = torch.zeros(shape, dtype=torch.long) if done is None else done.reshape(shape).long()
    ends = ends.reshape(-1, length)
    segment = ends.cumsum(-1) - ends  # a done step still belongs to the episode it ends
    row = torch.arange(ends.shape[0]).unsqueeze(-1) * (length + 1)
    return torch.unique(row + segment, return_inverse=True)[1].reshape(shape)


def episode_steps(episode: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each row's episode as 0..E-1 and its step within that episode (the episode's rows are in time order).

    Example:
        >>> [t.tolist() for t in episode_steps(torch.tensor([7, 7, 3, 7, 3]))]
        [[1, 1, 0, 1, 0], [0, 1, 0, 2, 1]]
    """
    _, episode = torch.unique(episode, return_inverse=True)
    order = torch.argsort(episode, stable=True)
    lengths = torch.bincount(episode)
    starts = lengths.cumsum(0) - lengths
    step = torch.empty_like(episode)
    step[order] = torch.arange(len(order)) - starts[episode[order]]
    return episode, step


def _get(td: TensorDictBase, key: NestedKey, role: str) -> torch.Tensor:
    value = td.get(key, None)
    if value is None:
        raise KeyError(f"transitions lack the {role} key {key!r}; present keys: "
                       f"{sorted(map(str, td.keys(True, True)))}")
    return value


def read_transitions(td: TensorDictBase, keys: TransitionKeys) -> Transitions:
    """Read and flatten (s, a, s') from ``td``; checks presence and shape agreement of the three entries.

    The tensors are detached: data collected by a policy with parameters outside ``torch.no_grad()`` carries
    its autograd graph in ``"action"``, and a detector never back-propagates into the data.
    """
    if not isinstance(td, TensorDictBase):
        raise TypeError(f"expected a TensorDict of transitions, got {type(td).__name__}")
    batch = td.batch_size
    obs = _get(td, keys.observation, "observation")
    act = _get(td, keys.action, "action")
    nxt = _get(td, keys.next_observation, "next-observation")
    for name, value in (("observation", obs), ("action", act), ("next observation", nxt)):
        if value.dim() != len(batch) + 1:
            raise ValueError(f"{name} must have shape [*batch, dim] with batch {list(batch)}, got {list(value.shape)}")
    if obs.shape != nxt.shape:
        raise ValueError(f"observation {list(obs.shape)} and next observation {list(nxt.shape)} shapes differ")
    n = batch.numel()
    return Transitions(
        obs.detach().reshape(n, obs.shape[-1]).float(),
        act.detach().reshape(n, act.shape[-1]).float(),
        nxt.detach().reshape(n, nxt.shape[-1]).float(),
        episode_ids(td).reshape(n),
    )


def read_fit_transitions(td: TensorDictBase, keys: TransitionKeys, name: str) -> Transitions:
    """:func:`read_transitions` for fitting or calibrating: an empty set, or NaN/Inf in s, a or s', is a
    ``ValueError`` that names ``name`` (the argument the user passed), before any training starts.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.zeros(4, 2), "action": torch.zeros(4, 1),
        ...                  "next": {"observation": torch.full((4, 2), float("nan"))}}, [4])
        >>> read_fit_transitions(td, TransitionKeys(), "nominal_train")
        Traceback (most recent call last):
        ValueError: 4 of 4 nominal_train transitions contain NaN/Inf in s, a or s'; clean or drop those episodes before fitting
    """
    data = read_transitions(td, keys)
    if len(data) == 0:
        raise ValueError(f"{name} is empty: no transitions to fit on")
    bad = ~data.finite_mask()
    if bad.any():
        raise ValueError(f"{int(bad.sum())} of {len(data)} {name} transitions contain NaN/Inf in s, a or s'; "
                         "clean or drop those episodes before fitting")
    return data


def split_by_episode(data: Transitions, fraction: float, generator: torch.Generator) -> tuple[Transitions, Transitions]:
    """Hold out ``fraction`` of the episodes (at least one) from ``data``: returns (train, held_out)."""
    episodes = data.episode.unique()
    if episodes.numel() < 2:
        raise ValueError("a validation split by episode needs at least 2 episodes, got 1; pass more episodes "
                         "or an explicit validation set")
    n_held = max(1, round(fraction * episodes.numel()))
    held = episodes[torch.randperm(episodes.numel(), generator=generator)[:n_held]]
    is_held = torch.isin(data.episode, held)
    return data.select(~is_held), data.select(is_held)
