"""Shipped policies: each file loads for its task, and reaches its recorded return within noise."""
from __future__ import annotations

import pytest
import torch

from torchrl_ood.envs import get_task, make_env
from torchrl_ood.trainers import load_policy, policy_card, shipped_tasks
from torchrl_ood.trainers.loader import POLICY_DIR, shipped_policies
from torchrl_ood.trainers.evaluation import evaluate

SHIPPED = shipped_tasks()
FAST = {"cartpole", "dm-cartpole", "reacher", "pusher", "reacher3d"}  # short horizons: a few episodes take ~1 s


def test_every_shipped_policy_has_a_card():
    for task in SHIPPED:
        card = policy_card(task)
        for key in ("frames", "wall_time_s", "machine", "threads", "eval_return_mean", "eval_return_std", "config",
                    "seed", "reference"):
            assert key in card, (task, key)


@pytest.mark.parametrize("task", SHIPPED)
def test_shipped_policy_loads_for_its_env(task):
    env = make_env(task, seed=0)
    policy = load_policy(task)
    td = env.rollout(5, policy, break_when_any_done=False)
    assert td["action"].shape == (5, *env.action_spec.shape)
    assert env.action_spec.is_in(td["action"][0])


def _check_return(task: str, episodes: int = 3) -> None:
    card = policy_card(task)
    env = make_env(task, seed=1234)
    torch.manual_seed(0)
    mean, _, returns = evaluate(env, load_policy(task, env=env), episodes, get_task(task).horizon)
    rec, std = card["eval_return_mean"], card["eval_return_std"]
    # within noise: 3 recorded stds of one episode, with a floor of 5 % of |return| (+1) for near-deterministic tasks
    tol = max(3.0 * std, 0.05 * abs(rec) + 1.0)
    assert mean >= rec - tol, f"{task}: {mean:.2f} ({returns}) vs recorded {rec:.2f} ± {std:.2f}"


@pytest.mark.parametrize("task", sorted(FAST & set(SHIPPED)))
def test_shipped_policy_reaches_recorded_return(task):
    _check_return(task)


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(set(SHIPPED) - FAST))
def test_shipped_policy_reaches_recorded_return_slow(task):
    _check_return(task)


@pytest.mark.skipif("dm-cartpole" not in SHIPPED, reason="dm-cartpole policy not shipped")
def test_shipped_policy_runs_in_a_collector():
    from torchrl.collectors import Collector

    collector = Collector(make_env("dm-cartpole", seed=0), load_policy("dm-cartpole"), frames_per_batch=20,
                          total_frames=40)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0]["action"].shape == (20, 1)


ROBUST = [stem for stem in shipped_policies() if stem.endswith("-robust")]


@pytest.mark.parametrize("stem", ROBUST)
def test_robust_fallback_loads_and_has_its_card(stem):
    """A shipped robust fallback is a second policy of its task (not listed as a task), loads for the task's env
    and its card records the randomisation it was trained with. Catches: a variant file taken for a task."""
    task = stem.removesuffix("-robust")
    assert stem not in shipped_tasks() and task in shipped_tasks()
    card = policy_card(stem)
    assert card["task"] == task and card["variant"] == "robust" and card["config"]["randomise"]
    assert card["randomised_eval"]["scenarios"] == card["config"]["randomise"]
    env = make_env(task, seed=0)
    td = env.rollout(5, load_policy(path=POLICY_DIR / f"{stem}.safetensors", env=env), break_when_any_done=False)
    assert env.action_spec.is_in(td["action"][0])
