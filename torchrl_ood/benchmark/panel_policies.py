"""The panel's policies: random-weight MLPs with Gaussian action noise, and the suite's shipped TD3 actors.

A random policy ``random-I`` of an env is the TD3 actor network (:func:`~torchrl_ood.trainers.networks.build_actor`,
hidden (64, 64), tanh-bounded to the action spec) with weights drawn from the seed ``crc32("panel/ENV/I")``, its
last layer scaled by a gain cycling through (0.3, 1, 3) — some policies barely move, some saturate — followed by
Gaussian action noise of std 0.1 × the half-range (seeded by the same seed, clipped to the bounds). ``shipped`` is
the deterministic TD3 actor of the suite task named by the panel env's ``shipped`` field.

Example:
    >>> from torchrl_ood.benchmark.panel_faults import make_panel_env
    >>> from torchrl_ood.benchmark.panel_policies import make_policy, policy_names
    >>> env = make_panel_env("dm-cartpole")
    >>> policy_names("dm-cartpole", random_policies=2)
    ['random-0', 'random-1', 'shipped']
    >>> env.rollout(5, make_policy("dm-cartpole", "random-1", env)[0])["action"].shape
    torch.Size([5, 1])
"""
from __future__ import annotations

import zlib

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import EnvBase

from torchrl_ood.benchmark.panel import get_env
from torchrl_ood.trainers.loader import load_policy, policy_sha256
from torchrl_ood.trainers.networks import build_actor

HIDDEN = (64, 64)
GAINS = (0.3, 1.0, 3.0)
NOISE = 0.1


class GaussianActionNoise(nn.Module):
    """``clip(action + N(0, (std · half-range)²), low, high)`` from its own seeded generator."""

    def __init__(self, low: torch.Tensor, high: torch.Tensor, std: float, seed: int):
        super().__init__()
        self.low, self.high, self.scale = low, high, std * (high - low) / 2
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        noise = torch.randn(action.shape, generator=self.generator, dtype=action.dtype)
        return (action + noise * self.scale).clamp(self.low, self.high)


def policy_names(env: str, random_policies: int) -> list[str]:
    """``random-0 .. random-(n-1)``, then ``shipped`` where the env has a shipped policy."""
    return [f"random-{i}" for i in range(random_policies)] + (["shipped"] if get_env(env).shipped else [])


def policy_seed(env: str, index: int) -> int:
    """The seed of random policy ``index`` of ``env``."""
    return zlib.crc32(f"panel/{env}/{index}".encode())


def make_policy(env_name: str, policy: str, env: EnvBase) -> tuple[TensorDictModule, dict]:
    """``(policy module, record)``: the record holds the seed and gain (random) or the file's SHA-256 (shipped)."""
    if policy == "shipped":
        record = policy_record(env_name, policy)
        return load_policy(record["task"], env=env), record
    record = policy_record(env_name, policy)
    seed, gain = record["seed"], record["gain"]
    low = env.action_spec.space.low.flatten().float()
    high = env.action_spec.space.high.flatten().float()
    torch.manual_seed(seed)
    actor = build_actor(env.observation_spec["observation"].shape[-1], low.numel(), HIDDEN, low, high)
    last = [m for m in actor.module.net.modules() if isinstance(m, nn.Linear)][-1]
    with torch.no_grad():
        last.weight.mul_(gain)
        last.bias.mul_(gain)
    noise = TensorDictModule(GaussianActionNoise(low, high, NOISE, seed), in_keys=["action"], out_keys=["action"])
    policy_module = TensorDictSequential(actor, noise)
    for p in policy_module.parameters():
        p.requires_grad_(False)
    return policy_module, record


def policy_record(env: str, policy: str) -> dict:
    """What identifies a panel policy: seed, gain, hidden sizes and noise (random), or task and SHA-256 (shipped)."""
    spec = get_env(env)
    if policy == "shipped":
        if spec.shipped is None:
            raise ValueError(f"panel env {env!r} has no shipped policy; use random-I")
        return {"task": spec.shipped, "sha256": policy_sha256(spec.shipped)}
    kind, _, index = policy.partition("-")
    if kind != "random" or not index.isdigit():
        raise ValueError(f"unknown panel policy {policy!r}; valid: 'random-I' (I >= 0) or 'shipped'")
    return {"seed": policy_seed(env, int(index)), "gain": GAINS[int(index) % len(GAINS)], "hidden": list(HIDDEN),
            "noise": NOISE}
