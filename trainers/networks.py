"""Actor and critic networks of the TD3 trainer, as TorchRL modules.

The actor is a deterministic MLP whose tanh output is rescaled to the action bounds, wrapped in a
``TensorDictModule`` reading ``"observation"`` and writing ``"action"``; the critic is a ``ValueOperator`` on
``("observation", "action")`` writing ``"state_action_value"``.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> actor = build_actor(4, 1, (32, 32), low=torch.tensor([-3.0]), high=torch.tensor([3.0]))
    >>> actor(TensorDict(observation=torch.zeros(2, 4), batch_size=[2]))["action"].shape
    torch.Size([2, 1])
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ValueOperator


class BoundedTanhActor(nn.Module):
    """An MLP ``obs -> action`` squashed by tanh into ``[low, high]`` (per dimension).

    The bounds are buffers, so they travel with the weights and a loader can check them against an env.
    Observations of another floating dtype (a raw gymnasium-MuJoCo ``GymEnv`` gives float64) are cast to the
    weights' dtype; the action keeps that dtype (float32, the dtype of those envs' action specs).

    Example:
        >>> import torch
        >>> net = BoundedTanhActor(3, 2, (8,), low=torch.tensor([-1.0, 0.0]), high=torch.tensor([1.0, 2.0]))
        >>> a = net(torch.randn(5, 3)); bool(((a >= torch.tensor([-1.0, 0.0])) & (a <= torch.tensor([1.0, 2.0]))).all())
        True
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int], low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.net = MLP(in_features=obs_dim, out_features=act_dim, num_cells=list(hidden_sizes),
                       activation_class=nn.ReLU)
        low = torch.as_tensor(low, dtype=torch.float32).reshape(act_dim)
        high = torch.as_tensor(high, dtype=torch.float32).reshape(act_dim)
        self.register_buffer("low", low.clone())
        self.register_buffer("high", high.clone())

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        observation = observation.to(self.low.dtype)
        return self.low + (torch.tanh(self.net(observation)) + 1.0) * 0.5 * (self.high - self.low)


def build_actor(obs_dim: int, act_dim: int, hidden_sizes: Sequence[int], low: torch.Tensor,
                high: torch.Tensor) -> TensorDictModule:
    """The deterministic TD3 actor: ``TensorDictModule(BoundedTanhActor, ["observation"] -> ["action"])``.

    Example:
        >>> import torch
        >>> build_actor(4, 1, (16,), torch.tensor([-1.0]), torch.tensor([1.0])).out_keys
        ['action']
    """
    return TensorDictModule(BoundedTanhActor(obs_dim, act_dim, hidden_sizes, low, high),
                            in_keys=["observation"], out_keys=["action"])


def build_critic(obs_dim: int, act_dim: int, hidden_sizes: Sequence[int]) -> ValueOperator:
    """A Q-network ``(observation, action) -> state_action_value`` (``TD3Loss`` makes two of it).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> q = build_critic(4, 1, (16,))
        >>> td = TensorDict(observation=torch.zeros(3, 4), action=torch.zeros(3, 1), batch_size=[3])
        >>> q(td)["state_action_value"].shape
        torch.Size([3, 1])
    """
    net = MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(hidden_sizes), activation_class=nn.ReLU)
    return ValueOperator(net, in_keys=["observation", "action"])
