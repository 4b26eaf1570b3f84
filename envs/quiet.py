"""Silence two messages from upstream code, exactly those, while the suite builds its envs.

- ``compiler attribute 'settotalmass' is deprecated``: MuJoCo warns when it compiles a model file that uses the
  attribute. It is in the upstream model files (gymnasium's ``half_cheetah.xml``, dm-control's ``cheetah.xml``),
  not ours, and printed once per env built (seven times in one demo run). MuJoCo reports it through its
  ``mju_user_warning`` callback (dm-control routes that callback to the ``absl`` logger).
- GLFW's ``The DISPLAY environment variable is missing``: a Python warning raised when dm-control's renderer
  imports GLFW on a machine without a display. The suite never renders.

Every other MuJoCo warning, log record and Python warning passes through unchanged.

Example:
    >>> from torchrl.envs import GymEnv
    >>> from torchrl_ood.envs.quiet import quiet_upstream_warnings
    >>> with quiet_upstream_warnings():
    ...     env = GymEnv("HalfCheetah-v5")  # no settotalmass warning
"""
from __future__ import annotations

import contextlib
import ctypes
import logging
import sys
import warnings

import mujoco

__all__ = ["quiet_upstream_warnings"]

_SETTOTALMASS = "compiler attribute 'settotalmass' is deprecated"
_NO_DISPLAY = r".*The DISPLAY environment variable is missing"


class _DropSetTotalMass(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(_SETTOTALMASS)


@contextlib.contextmanager
def quiet_upstream_warnings():
    """Inside the block, drop the ``settotalmass`` and GLFW no-display messages (see the module docstring)."""
    previous = mujoco.get_mju_user_warning()

    @ctypes.CFUNCTYPE(None, ctypes.c_char_p)
    def forward(message: bytes) -> None:
        text = message.decode(errors="replace")
        if text.startswith(_SETTOTALMASS):
            return
        if previous is not None:
            previous(message)
        else:  # MuJoCo's default handler prints the warning this way
            sys.stdout.write(f"WARNING: {text}\n\n")

    absl_filter, absl = _DropSetTotalMass(), logging.getLogger("absl")
    mujoco.set_mju_user_warning(forward)
    absl.addFilter(absl_filter)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_NO_DISPLAY, module="glfw")
            yield
    finally:
        absl.removeFilter(absl_filter)
        if mujoco.get_mju_user_warning() is forward:  # dm-control installs its own handler on first import: keep it
            mujoco.set_mju_user_warning(previous)
