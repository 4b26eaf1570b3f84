"""The applications: one module per ``torchrl-ood`` command, built on the library; no library module imports them."""
