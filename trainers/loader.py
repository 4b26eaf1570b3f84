"""Load a shipped (or user-trained) TD3 actor as a TorchRL policy module, and name the policy file that ran.

Shipped policies live in ``trainers/policies/<task>.safetensors`` (actor weights only, safetensors: loading
never executes code) next to a ``<task>.json`` model card. :func:`load_policy` rebuilds the deterministic actor
and refuses files that do not fit the env: wrong observation/action sizes or action bounds, unknown task names,
truncated or corrupted files. :func:`resolve_policy` turns a command's ``--policy`` value (``"shipped"``,
``"random"`` or a file) into a policy; :func:`policy_sha256` is the fingerprint results record.

Example:
    >>> from torchrl_ood.envs import make_env
    >>> from torchrl_ood.trainers import load_policy, shipped_tasks
    >>> if "cartpole" in shipped_tasks():
    ...     policy = load_policy("cartpole")
    ...     td = make_env("cartpole", seed=0).rollout(200, policy)
"""
from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule

from torchrl_ood.checkpoint import CheckpointError, load_tensors
from torchrl_ood.envs import TASKS, get_task, make_env
from torchrl_ood.trainers.networks import build_actor

POLICY_DIR = Path(__file__).resolve().parent / "policies"
ACTOR_KIND = "td3-actor"

__all__ = ["load_policy", "shipped_tasks", "shipped_policies", "POLICY_DIR", "policy_card", "resolve_policy",
           "policy_sha256"]


def shipped_policies() -> list[str]:
    """Stems of every shipped policy file: the tasks' primaries (``"cartpole"``) and their variants
    (``"cartpole-robust"``: the robust fallback trained with domain randomisation).

    Example:
        >>> set(shipped_tasks()) <= set(shipped_policies())
        True
    """
    return sorted(p.stem for p in POLICY_DIR.glob("*.safetensors"))


def shipped_tasks() -> list[str]:
    """Names of the tasks that have a shipped (primary) policy file.

    Example:
        >>> isinstance(shipped_tasks(), list)
        True
    """
    return [stem for stem in shipped_policies() if stem in TASKS]


def policy_card(task: str) -> dict:
    """The JSON model card of a shipped policy (frames, wall time, eval return, config, reference return).

    Example:
        >>> if "cartpole" in shipped_tasks():
        ...     assert "eval_return_mean" in policy_card("cartpole")
    """
    path = POLICY_DIR / f"{task}.json"
    if not path.is_file():
        raise ValueError(f"no model card for task {task!r}; shipped: {', '.join(shipped_tasks()) or 'none'}")
    return json.loads(path.read_text())


def _env_dims(env) -> tuple[int, int, torch.Tensor, torch.Tensor]:
    obs_dim = int(env.observation_spec["observation"].shape[-1])
    spec = env.action_spec
    return obs_dim, int(spec.shape[-1]), spec.space.low.float().reshape(-1), spec.space.high.float().reshape(-1)


def load_policy(task: str | None = None, *, path: str | os.PathLike | None = None, env=None) -> TensorDictModule:
    """The deterministic TD3 actor for ``task`` (or from ``path``), checked against ``env``.

    Args:
        task: a task of the suite; without ``path`` its shipped file is loaded.
        path: a ``.safetensors`` actor file written by the trainer (``best_actor.safetensors``).
        env: the env the policy will act in. Default: ``make_env(task)`` (task from the argument or the file).

    Returns:
        ``TensorDictModule`` reading ``"observation"``, writing ``"action"`` (eval mode, no grad needed), usable
        in ``env.rollout`` and collectors.

    Raises:
        ValueError: unknown task (the message lists valid and shipped ones), no shipped file, or a file whose
            observation / action shapes or action bounds differ from the env's.
        torchrl_ood.checkpoint.CheckpointError: a truncated, corrupted or foreign file (a ``ValueError`` too).

    Example:
        >>> load_policy("no-such-task")
        Traceback (most recent call last):
        ...
        ValueError: unknown task 'no-such-task'; valid tasks: cartpole, halfcheetah, pusher, reacher, reacher3d, dm-cartpole, dm-cheetah, dm-reacher, hopper, walker2d, ant
    """
    if task is None and path is None:
        raise ValueError("load_policy needs a task name or a path")
    if task is not None:
        get_task(task)  # unknown task -> ValueError listing the valid names
    if path is None:
        path = POLICY_DIR / f"{task}.safetensors"
        if not path.is_file():
            raise ValueError(f"no shipped policy for task {task!r}; shipped: {', '.join(shipped_tasks()) or 'none'}"
                             " (train one with `torchrl-ood train-policy --task ...` and pass path=...)")
        card = POLICY_DIR / f"{task}.json"
        if card.is_file() and policy_card(task).get("solved") is False:
            c = policy_card(task)
            warnings.warn(f"the shipped {task!r} policy is under-trained: eval return {c['eval_return_mean']:.1f} "
                          f"< solved threshold {c['reference'].get('solved_threshold')} after {c['frames']} frames "
                          f"(see trainers/policies/{task}.json)", UserWarning, stacklevel=2)
    tensors, meta = load_tensors(path, kind=ACTOR_KIND)
    try:
        obs_dim, act_dim = int(meta["obs_dim"]), int(meta["act_dim"])
        hidden = tuple(int(h) for h in meta["hidden_sizes"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: actor metadata incomplete ({e})") from None
    file_task = meta.get("task")
    if env is None:
        name = task or file_task
        if name is None:
            raise ValueError(f"{path}: the file names no task; pass env=")
        env = make_env(name)
    e_obs, e_act, e_low, e_high = _env_dims(env)
    if (obs_dim, act_dim) != (e_obs, e_act):
        raise ValueError(f"{path}: policy for observation size {obs_dim} / action size {act_dim} (task "
                         f"{file_task!r}), but the env has observation size {e_obs} / action size {e_act}")
    actor = build_actor(obs_dim, act_dim, hidden, e_low, e_high)
    try:
        actor.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not match the actor described in its metadata: {e}") from None
    low, high = actor.module.low, actor.module.high
    if not (torch.allclose(low, e_low) and torch.allclose(high, e_high)):
        raise ValueError(f"{path}: policy action bounds [{low.tolist()}, {high.tolist()}] differ from the env's "
                         f"[{e_low.tolist()}, {e_high.tolist()}]")
    actor.eval()
    for p in actor.parameters():
        p.requires_grad_(False)
    return actor


def resolve_policy(task: str, policy: str) -> tuple[TensorDictModule | None, str]:
    """``"shipped"`` (the task's shipped TD3 actor), ``"random"`` (uniform actions) or a path to a policy file:
    ``(policy module or None for random actions, what it is in words)``.

    Example:
        >>> resolve_policy("cartpole", "random")
        (None, 'random actions')
    """
    if policy == "random":
        return None, "random actions"
    if policy == "shipped":
        if task not in shipped_tasks():
            print(f"note: no shipped policy for {task!r} yet (shipped: {shipped_tasks()}); using random actions")
            return None, "random actions"
        return load_policy(task), f"shipped TD3 policy for {task}"
    return load_policy(path=policy, env=make_env(task)), f"policy file {policy}"


def policy_sha256(stem: str | None = None, *, path: str | os.PathLike | None = None) -> str:
    """The SHA-256 (hex) of a policy file: the shipped ``<stem>.safetensors``, or the file at ``path``.

    Example:
        >>> if "cartpole" in shipped_policies():
        ...     assert len(policy_sha256("cartpole")) == 64
    """
    path = POLICY_DIR / f"{stem}.safetensors" if path is None else Path(path)
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
