"""Sensor perturbations: which dims, when, how much; seeded; bad input."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv, check_env_specs

from torchrl_ood.envs import make_env
from torchrl_ood.transforms import (
    InjectionSchedule,
    SensorCalibration,
    SensorDrift,
    SensorNoise,
    SensorShutdown,
)
from test_perturbations import fixed_actions, rollout

torch.set_num_threads(1)

ONSET, N = 4, 12


def perturbed_rollout(transform, task="halfcheetah"):
    actions = fixed_actions(N, make_env(task).action_spec.shape[-1])
    ref = rollout(make_env(task), actions)
    env = TransformedEnv(make_env(task), transform, auto_unwrap=False)
    check_env_specs(env)
    return ref, rollout(env, actions), env.transform


def test_noise_on_a_random_third_redrawn_each_reset():
    ref, out, t = perturbed_rollout(SensorNoise(0.0, 0.12, seed=0, schedule=InjectionSchedule(step=ONSET)))
    obs, obs_ref = out["next", "observation"], ref["next", "observation"]
    assert torch.equal(obs[:ONSET], obs_ref[:ONSET])
    changed = obs[ONSET:] != obs_ref[ONSET:]
    assert changed.all(0).sum() == round(17 / 3)  # the same 6 dims, every perturbed step
    assert torch.equal(changed[0], t.affected_dims)
    assert out["next", "ood_label"][:, 0].tolist() == [False] * ONSET + [True] * (N - ONSET)
    env = TransformedEnv(make_env("halfcheetah"), SensorNoise(0.0, 0.12, seed=0), auto_unwrap=False)
    masks = []
    for _ in range(5):
        env.reset()
        masks.append(env.transform.affected_dims.clone())
    assert all(m.sum() == 6 for m in masks)
    assert any(not torch.equal(m, masks[0]) for m in masks)


def test_noise_statistics():
    t = SensorNoise(1.0, 2.0, dims=[0], seed=0)
    t._reset(TensorDict({}, [4000]), TensorDict({"observation": torch.zeros(4000, 3)}, [4000]))
    out = t._step(TensorDict({}, [4000]), TensorDict({"observation": torch.zeros(4000, 3)}, [4000]))
    x = out["observation"]
    assert abs(x[:, 0].mean() - 1.0) < 0.1 and abs(x[:, 0].std() - 2.0) < 0.1
    assert (x[:, 1:] == 0).all()
    assert out["ood_label"].all()


@pytest.mark.parametrize(
    "transform, expected",
    [
        (SensorShutdown(dims=[0, 2]), lambda x, t: x * torch.tensor([0.0, 1, 0, 1])),
        (SensorCalibration(3.0, dims=[1]), lambda x, t: x * torch.tensor([1.0, 3, 1, 1])),
        (SensorDrift(5.0, dims=[2]), lambda x, t: x + torch.outer(t / 5.0, torch.tensor([0.0, 0, 1, 0]))),
    ],
)
def test_shutdown_calibration_drift_exact(transform, expected):
    transform.schedule = InjectionSchedule(step=ONSET)
    ref, out, _ = perturbed_rollout(transform, task="cartpole")
    n = min(len(ref), len(out))
    assert n > ONSET + 2
    obs, obs_ref = out["next", "observation"][:n], ref["next", "observation"][:n]
    assert torch.equal(obs[:ONSET], obs_ref[:ONSET])
    # the corruption does not feed back into the physics: compare with the clean observation of the same step
    t = torch.arange(1, n - ONSET + 1, dtype=torch.float32)  # drift counts perturbed steps from 1
    torch.testing.assert_close(obs[ONSET:], expected(obs_ref[ONSET:], t))


def test_seeded_and_magnitude():
    def run(seed, magnitude=1.0):
        s = InjectionSchedule(step=0, magnitude=magnitude)
        return perturbed_rollout(SensorNoise(0.0, 1.0, seed=seed, schedule=s), "hopper")[1]["next", "observation"]

    assert torch.equal(run(3), run(3))
    assert not torch.equal(run(3), run(4))
    ref = perturbed_rollout(SensorShutdown(schedule=InjectionSchedule(step=0, magnitude=0.0)), "hopper")
    assert torch.equal(ref[0]["next", "observation"], ref[1]["next", "observation"])


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: SensorNoise(0.0, -1.0), "std must be >= 0"),
        (lambda: SensorDrift(0.0), "c must be > 0"),
        (lambda: SensorNoise(0.0, 1.0, fraction=0.0), "fraction"),
        (lambda: SensorShutdown(dims=[]), "at least one"),
    ],
)
def test_bad_parameters(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_dim_out_of_range_fails_at_construction():
    with pytest.raises(ValueError, match=r"dims \[17\] out of range for 'observation' of size 17"):
        TransformedEnv(make_env("halfcheetah"), SensorShutdown(dims=[0, 17]), auto_unwrap=False)
