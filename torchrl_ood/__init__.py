"""torchrl-ood: out-of-distribution detection for RL agents, as a TorchRL plugin."""
from torchrl_ood._version import __version__

__all__ = ["__version__"]
