"""The applications: one module per ``torchrl-ood`` command (``torchrl_ood.cli.COMMANDS`` points here), built on
the library; no module outside ``apps/`` imports them.

Example:
    >>> from torchrl_ood.cli import COMMANDS
    >>> all(module.startswith("torchrl_ood.apps.") for module, _ in COMMANDS.values())
    True
"""
