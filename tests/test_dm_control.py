"""dm-control tasks as a new user meets them (issue 18, items 2 and 8): several observation keys, float64 actions,
and the upstream messages printed while envs are built."""
import ctypes
import logging
import os
import subprocess
import sys
import warnings

import mujoco
import pytest
import torch
from torchrl.envs import CatTensors, DMControlEnv, DoubleToFloat, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_ood import OODTransform, PEDM
from torchrl_ood.envs import make_env, observation_vector
from torchrl_ood.envs.quiet import quiet_upstream_warnings


def vector_env(domain, task, max_steps=30):
    base = DMControlEnv(domain, task)
    env = TransformedEnv(base, observation_vector(base))
    env.append_transform(StepCounter(max_steps=max_steps))
    return env


def test_separate_layers_break_rand_action_the_helper_does_not():
    """The trap: CatTensors and DoubleToFloat as nested layers break ``rand_action``; the helper's Compose passes.

    Mutation caught: ``observation_vector`` leaving out ``DoubleToFloat`` (float64 observations and actions) or
    dropping an entry (the observation is shorter than position + velocity)."""
    base = DMControlEnv("cartpole", "balance")
    layered = TransformedEnv(TransformedEnv(base, CatTensors(in_keys=["position", "velocity"], out_key="observation"),
                                            auto_unwrap=False), DoubleToFloat(), auto_unwrap=False)
    with pytest.raises(RuntimeError, match="modify the action"):
        layered.rand_action()
    env = vector_env("cartpole", "balance")
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (5,) and env.observation_spec["observation"].dtype == torch.float32
    assert env.action_spec.dtype == torch.float32
    assert env.rand_action()["action"].dtype == torch.float32


@pytest.mark.parametrize("domain,task,dim", [("reacher", "easy", 6), ("walker", "walk", 24)])
def test_helper_passes_check_env_specs_batched_and_under_the_monitor(domain, task, dim):
    """Reacher (three entries) and walker (a one-element ``height`` entry): specs, batched rollout, monitor.

    Mutation caught: reading the keys after a transform (``pixels``-style keys kept, or ``observation`` itself
    concatenated twice) changes the dimension; a wrong spec fails ``check_env_specs``."""
    env = vector_env(domain, task)
    check_env_specs(env)
    batched = SerialEnv(2, lambda: vector_env(domain, task))
    check_env_specs(batched)
    env.set_seed(0)
    episodes = torch.stack([env.rollout(30, break_when_any_done=False) for _ in range(3)])
    assert episodes["next", "observation"].shape == (3, 30, dim)
    detector = PEDM.fit(episodes, hidden=(8,), max_epochs=1, particles=4, progress=False).calibrate(episodes)
    monitored = TransformedEnv(vector_env(domain, task), OODTransform(detector), auto_unwrap=False)
    check_env_specs(monitored)
    assert monitored.rollout(5)["next", "ood_score"].shape == (5, 1)


def test_helper_refuses_an_env_without_observation_entries():
    """Mutation caught: removing the empty-keys check (CatTensors fails later, far from the cause)."""
    with pytest.raises(ValueError, match="no observation entry to concatenate"):
        observation_vector(DMControlEnv("cartpole", "balance"), exclude=("position", "velocity"))


def test_make_env_dm_control_uses_the_helper():
    """Mutation caught: ``make_env`` building its own Compose that drifts from the documented one."""
    env = make_env("dm-reacher")
    check_env_specs(env)
    assert [type(t) for t in env.transform] == [CatTensors, DoubleToFloat, StepCounter]


def test_building_envs_prints_no_settotalmass_warning(capfd, caplog):
    """halfcheetah (gymnasium) and dm-cheetah (dm-control, absl logging) compile a model with ``settotalmass``.

    Mutation caught: removing ``quiet_upstream_warnings`` from ``make_env`` (the message comes back: checked),
    or its absl filter (dm-cheetah's copy comes back)."""
    caplog.set_level(logging.WARNING)
    make_env("dm-cheetah")  # after dm-control's import, MuJoCo's warnings go to the absl logger
    make_env("halfcheetah")
    captured = capfd.readouterr()
    assert "settotalmass" not in captured.out + captured.err + caplog.text


def test_glfw_display_warning_is_dropped_and_other_warnings_pass(recwarn):
    """The GLFW message (as glfw raises it) is dropped inside the block; any other warning, also from glfw, passes.

    Mutation caught: ignoring every warning (the second assertion), or the wrong module / message pattern."""
    glfw_says = dict(category=UserWarning, filename="glfw/__init__.py", lineno=921, module="glfw")
    with quiet_upstream_warnings():
        warnings.warn_explicit("(65550) b'X11: The DISPLAY environment variable is missing'", **glfw_says)
        warnings.warn_explicit("(65544) b'some other GLFW error'", **glfw_says)
    assert [str(w.message) for w in recwarn] == ["(65544) b'some other GLFW error'"]


@pytest.mark.slow
def test_a_fresh_interpreter_building_the_suite_prints_neither_upstream_message():
    """The real thing, once per process: dm-control's first import (GLFW) and the settotalmass models."""
    code = ("from torchrl_ood.envs import make_env\n"
            "for t in ('dm-cheetah', 'dm-cartpole', 'halfcheetah'): make_env(t).rollout(2)\n")
    environ = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MUJOCO_GL")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=environ, timeout=300)
    assert out.returncode == 0, out.stderr
    text = out.stdout + out.stderr
    assert "settotalmass" not in text and "DISPLAY" not in text, text


def test_other_mujoco_warnings_reach_the_previous_handler():
    """Only the one message is dropped: another MuJoCo warning reaches the handler installed before the block.

    Mutation caught: a handler that drops every MuJoCo warning; not restoring the previous handler on exit."""
    seen = []
    previous = mujoco.get_mju_user_warning()
    collect = ctypes.CFUNCTYPE(None, ctypes.c_char_p)(seen.append)
    mujoco.set_mju_user_warning(collect)
    try:
        with quiet_upstream_warnings():
            handler = mujoco.get_mju_user_warning()
            handler(b"compiler attribute 'settotalmass' is deprecated and will be removed")
            handler(b"Nan, Inf or huge value in QACC at DOF 0")
        assert mujoco.get_mju_user_warning() is collect
    finally:
        mujoco.set_mju_user_warning(previous)
    assert seen == [b"Nan, Inf or huge value in QACC at DOF 0"]
