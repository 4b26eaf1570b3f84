"""The TD3 trainer that produces the monitored policies, and the shipped policies (installed as ``torchrl_ood.trainers``).

Example:
    >>> from torchrl_ood.trainers import TD3Config, train, load_policy
    >>> TD3Config.for_task("cartpole").hidden_sizes
    (256, 256)
"""
from torchrl_ood.trainers.config import TD3Config
from torchrl_ood.trainers.loader import load_policy, policy_card, shipped_policies, shipped_tasks
from torchrl_ood.trainers.td3 import train

__all__ = ["TD3Config", "train", "load_policy", "policy_card", "shipped_policies", "shipped_tasks"]
