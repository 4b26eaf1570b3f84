"""Evaluate a TD3 actor (deterministic returns) and export its weights as a policy file :func:`load_policy` reads.

Example:
    >>> import os, tempfile
    >>> from torchrl_ood.envs import make_env
    >>> from torchrl_ood.trainers import TD3Config, load_policy
    >>> from torchrl_ood.trainers.networks import build_actor
    >>> env = make_env("cartpole", seed=0)
    >>> actor = build_actor(4, 1, (8,), env.action_spec.space.low, env.action_spec.space.high)
    >>> path = os.path.join(tempfile.mkdtemp(), "actor.safetensors")
    >>> export_actor(path, actor.state_dict(), TD3Config(hidden_sizes=(8,)), 4, 1)
    >>> mean, std, returns = evaluate(env, load_policy(path=path, env=env), episodes=1, max_steps=200)
"""
from __future__ import annotations

import os
from typing import Any

import torch
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_ood.checkpoint import save_tensors
from torchrl_ood.envs import get_task
from torchrl_ood.trainers.config import TD3Config
from torchrl_ood.trainers.loader import ACTOR_KIND

__all__ = ["evaluate", "export_actor"]


def evaluate(env, actor, episodes: int, max_steps: int) -> tuple[float, float, list[float]]:
    """Deterministic returns of ``actor`` over ``episodes`` episodes of ``env``: ``(mean, std, returns)``.

    Example:
        >>> import torch
        >>> from torchrl_ood.envs import make_env
        >>> from torchrl_ood.trainers.networks import build_actor
        >>> env = make_env("cartpole", seed=0)
        >>> actor = build_actor(4, 1, (8,), env.action_spec.space.low, env.action_spec.space.high)
        >>> mean, std, rets = evaluate(env, actor, episodes=2, max_steps=200)
        >>> len(rets)
        2
    """
    returns = []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(episodes):
            td = env.rollout(max_steps, actor, break_when_any_done=True)
            returns.append(float(td["next", "reward"].sum()))
    t = torch.tensor(returns)
    return float(t.mean()), float(t.std(unbiased=False)) if len(returns) > 1 else 0.0, returns


def export_actor(path: str | os.PathLike, actor_state: dict[str, torch.Tensor], cfg: TD3Config, obs_dim: int,
                 act_dim: int, metadata: dict[str, Any] | None = None) -> None:
    """Write actor weights (only) to a safetensors file of kind ``"td3-actor"`` that :func:`torchrl_ood.trainers.load_policy` reads.

    Example:
        >>> import tempfile, os, torch
        >>> from torchrl_ood.trainers.networks import build_actor
        >>> a = build_actor(4, 1, (8,), torch.tensor([-3.0]), torch.tensor([3.0]))
        >>> p = os.path.join(tempfile.mkdtemp(), "a.safetensors")
        >>> export_actor(p, a.state_dict(), TD3Config(hidden_sizes=(8,)), 4, 1)
    """
    task = get_task(cfg.task)
    meta = {"task": cfg.task, "env_id": task.env_id, "backend": task.backend, "horizon": task.horizon,
            "obs_dim": obs_dim, "act_dim": act_dim, "hidden_sizes": list(cfg.hidden_sizes),
            "activation": "relu", "seed": cfg.seed}
    meta.update(metadata or {})
    save_tensors(path, {k: v for k, v in actor_state.items()}, kind=ACTOR_KIND, metadata=meta)
