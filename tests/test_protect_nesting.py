"""``protect`` on an env the user perturbed by hand: the monitor judges the policy's action, not the perturbed one.

A user who writes ``TransformedEnv(base, ActionFactor(...))`` and calls ``protect`` on it used to get one
``Compose(ActionFactor, OODTransform, InitTracker)``: every transform's ``_step`` sees the inverse-transformed
input, so the monitor scored the perturbed action, and its online scores differed from the offline scores of the
same rollout.
"""
import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv

from torchrl_ood import PEDM, SCORE_TOLERANCE, protect
from torchrl_ood.transforms import ActionFactor, InjectionSchedule


def _base():
    return TransformedEnv(GymEnv("InvertedPendulum-v5"), DoubleToFloat())


@pytest.fixture(scope="module")
def fitted():
    torch.manual_seed(0)
    policy = TensorDictModule(nn.Linear(4, 1), in_keys=["observation"], out_keys=["action"])
    env = _base()
    env.set_seed(0)
    with torch.no_grad():
        data = torch.stack([env.rollout(30, policy, break_when_any_done=False) for _ in range(4)])
    return policy, PEDM.fit(data, hidden=(16,), max_epochs=3, progress=False).calibrate(data)


def test_protect_scores_the_policy_action_on_a_hand_perturbed_env(fitted):
    """Online scores equal the offline scores of the rollout (whose ``"action"`` is the policy's), while the
    env really ran the halved action.

    Fails on the append_transform version of ``protect`` (online scores computed from the halved action)."""
    policy, detector = fitted
    user_env = TransformedEnv(_base(), ActionFactor(0.5, schedule=InjectionSchedule(step=0)), auto_unwrap=False)
    env, guarded = protect(user_env, detector, policy, fallback=None)
    env.set_seed(1)
    with torch.no_grad():
        td = env.rollout(20, guarded, break_when_any_done=False)
    assert td["next", "ood_label"].all()  # the factor acted on every step, across resets
    offline = detector.score(td)
    torch.testing.assert_close(td["next", "ood_score"].reshape(-1), offline.reshape(-1), **SCORE_TOLERANCE)
