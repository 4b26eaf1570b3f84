"""The TD3 trainer that produces the monitored policies, and the shipped policies (installed as ``torchrl_ood.trainers``).

Example:
    >>> from torchrl_ood.trainers import TD3Config, train, load_policy
    >>> TD3Config.for_task("cartpole").hidden_sizes
    (256, 256)
"""
from torchrl_ood.trainers.config import TD3Config
from torchrl_ood.trainers.loader import load_policy, policy_card, shipped_policies, shipped_tasks


def train(config, resume: bool = False):
    """Train TD3 (see :func:`torchrl_ood.trainers.td3.train`).

    Example:
        >>> import tempfile
        >>> cfg = TD3Config.for_task("cartpole", total_frames=100, init_random_frames=100, frames_per_batch=50,
        ...                          hidden_sizes=(8,), eval_episodes=1, progress=False, out_dir=tempfile.mkdtemp())
        >>> train(cfg).frames
        100
    """
    from torchrl_ood.trainers.td3 import train as _train

    return _train(config, resume=resume)


__all__ = ["TD3Config", "train", "load_policy", "policy_card", "shipped_policies", "shipped_tasks"]
