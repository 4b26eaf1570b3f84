"""Perturbation transforms: schedule, labels, action perturbations (bit-identical before the onset, policy action kept)."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv, TransformedEnv, check_env_specs

from torchrl_ood.envs import make_env
from torchrl_ood.transforms import (
    ActionFactor,
    ActionNoise,
    ActionOffset,
    InjectionSchedule,
    action_perturbations,
)

torch.set_num_threads(1)


class ReplayPolicy:
    """Plays a fixed sequence of actions, so two envs receive exactly the same policy actions."""

    def __init__(self, actions):
        self.actions, self.i = actions, 0

    def __call__(self, td):
        td["action"] = self.actions[self.i % len(self.actions)].clone()
        self.i += 1
        return td


def fixed_actions(n, dim, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, dim, generator=g) * 2 - 1


def rollout(env, actions, seed=0, **kw):
    env.set_seed(seed)
    return env.rollout(len(actions), ReplayPolicy(actions), **kw)


# ---- schedule --------------------------------------------------------------------------------------------
def test_schedule_fixed_and_drawn():
    assert InjectionSchedule(step=7).onsets(torch.arange(3), torch.zeros(3, dtype=torch.long)).tolist() == [7] * 3
    s = InjectionSchedule(low=2, horizon=50, seed=3)
    a = s.onsets(torch.arange(64), torch.zeros(64, dtype=torch.long))
    assert ((a >= 2) & (a < 50)).all() and len(set(a.tolist())) > 10  # per sub-env draws differ
    b = s.onsets(torch.arange(64), torch.ones(64, dtype=torch.long))
    assert not torch.equal(a, b)  # per episode draws differ
    again = InjectionSchedule(low=2, horizon=50, seed=3).onsets(torch.arange(64), torch.zeros(64, dtype=torch.long))
    assert torch.equal(a, again)  # seeded


@pytest.mark.parametrize(
    "kwargs, match",
    [({}, "either"), ({"step": 1, "horizon": 5}, "either"), ({"step": -1}, ">= 0"),
     ({"horizon": 5, "low": 5}, "low < horizon"), ({"step": 0, "magnitude": -1}, "magnitude"),
     ({"step": 0, "seed": -2}, "seed")],
)
def test_schedule_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        InjectionSchedule(**kwargs)


# ---- actions ---------------------------------------------------------------------------------------------
ACTION_CASES = {
    "offset": lambda s: ActionOffset(0.2, schedule=s),
    "factor": lambda s: ActionFactor(1.5, schedule=s),
    "noise": lambda s: ActionNoise(0.2, seed=0, schedule=s),
    "combined": lambda s: action_perturbations(offset=0.2, factor=1.5, std=0.2, schedule=s, seed=0),
}


@pytest.mark.parametrize("name", ACTION_CASES)
def test_action_onset_bit_identical_then_different(name):
    onset, n = 6, 15
    actions = fixed_actions(n, 6)
    ref = rollout(make_env("halfcheetah"), actions)
    env = TransformedEnv(make_env("halfcheetah"), ACTION_CASES[name](InjectionSchedule(step=onset)),
                         auto_unwrap=False)
    out = rollout(env, actions)
    obs, obs_ref = out["next", "observation"], ref["next", "observation"]
    assert torch.equal(obs[:onset], obs_ref[:onset])
    assert (obs[onset] != obs_ref[onset]).any()
    label = out["next", "ood_label"]
    assert label.dtype == torch.bool and label.shape == (n, 1)
    assert label[:, 0].tolist() == [False] * onset + [True] * (n - onset)
    assert not out["ood_label"][0].item()  # reset writes False
    torch.testing.assert_close(out["action"], actions, rtol=0, atol=0)  # the rollout keeps the policy's action


def test_action_order_and_clip():
    """Combined: clip((a + offset) * factor + noise), offset first; clipped to the action spec."""
    base = GymEnv("HalfCheetah-v5")
    t = action_perturbations(offset=0.1, factor=2.0)  # no noise: checkable exactly
    env = TransformedEnv(base, t)
    td = env.reset()
    td["action"] = torch.tensor([0.0, 0.2, -0.2, 0.4, -0.9, 0.45])
    out = env.transform.inv(td.clone())["action"]
    torch.testing.assert_close(out, torch.tensor([0.2, 0.6, -0.2, 1.0, -1.0, 1.0]))


def test_action_noise_seeded():
    actions = fixed_actions(10, 6)
    runs = [rollout(TransformedEnv(make_env("halfcheetah"), ActionNoise(0.3, seed=5), auto_unwrap=False), actions)
            for _ in range(2)]
    other = rollout(TransformedEnv(make_env("halfcheetah"), ActionNoise(0.3, seed=6), auto_unwrap=False), actions)
    assert torch.equal(runs[0]["next", "observation"], runs[1]["next", "observation"])
    assert not torch.equal(runs[0]["next", "observation"], other["next", "observation"])


def test_magnitude_zero_is_nominal():
    actions = fixed_actions(8, 6)
    ref = rollout(make_env("halfcheetah"), actions)
    env = TransformedEnv(make_env("halfcheetah"), ActionOffset(0.5, schedule=InjectionSchedule(step=0, magnitude=0)),
                         auto_unwrap=False)
    out = rollout(env, actions)
    assert torch.equal(out["next", "observation"], ref["next", "observation"])
    assert out["next", "ood_label"].all()  # still labelled: the schedule says it is injected


def test_action_noise_bad_std():
    with pytest.raises(ValueError, match="std"):
        ActionNoise(-0.1)
    with pytest.raises(ValueError, match="at least one"):
        action_perturbations()


def test_action_on_dummy_data_without_env():
    t = ActionOffset(1.0, schedule=InjectionSchedule(step=1))
    td = TensorDict({"action": torch.zeros(3, 2)}, batch_size=[3])
    with pytest.raises(RuntimeError, match="has not seen a reset"):
        t.inv(td)
    t._reset(td, td.empty())
    assert torch.equal(t.inv(td)["action"], torch.zeros(3, 2))  # step 0 < onset: unchanged
    t._step(td, TensorDict({}, batch_size=[3]))
    assert torch.equal(t.inv(td)["action"], torch.ones(3, 2))  # no env, no spec: not clipped
    assert torch.equal(td["action"], torch.zeros(3, 2))  # inv does not modify its input


def test_specs_and_nested_rollout_keeps_policy_action():
    env = TransformedEnv(make_env("pusher"), ActionOffset(0.3), auto_unwrap=False)
    check_env_specs(env)
    outer = TransformedEnv(env, ActionFactor(1.0), auto_unwrap=False)  # any transform above sees the policy action
    actions = fixed_actions(5, 7)
    out = rollout(outer, actions)
    assert torch.equal(out["action"], actions)


def test_action_in_replay_buffer_is_a_clear_error():
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    rb = ReplayBuffer(storage=LazyTensorStorage(10))
    rb.append_transform(ActionOffset(0.1))
    with pytest.raises(RuntimeError, match="replay buffer"):
        rb.extend(TensorDict({"action": torch.zeros(4, 2)}, batch_size=[4]))


def test_action_parameter_shape_checked_when_appended():
    with pytest.raises(ValueError, match=r"offset of shape \(3,\) does not fit the action of shape \(6,\)"):
        TransformedEnv(make_env("halfcheetah"), ActionOffset([0.1, 0.2, 0.3]), auto_unwrap=False)
    per_dim = TransformedEnv(make_env("halfcheetah"), ActionFactor([1.0] * 5 + [2.0]), auto_unwrap=False)
    check_env_specs(per_dim)
