"""TorchRL's transform test pattern (the eleven cases) for one action, one physics and one sensor perturbation, and
the two AR-noise transforms (observation: sensor-like; state: physics-like)."""
import functools

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, StepCounter, TransformedEnv, check_env_specs

from torchrl_ood.envs import make_env
from torchrl_ood.transforms import ActionOffset, ARObservationNoise, ARStateNoise, BodyMassFactor, InjectionSchedule, \
    SensorNoise

torch.set_num_threads(1)

MAKERS = {
    "action": lambda: ActionOffset(0.2, schedule=InjectionSchedule(step=2)),
    "physics": lambda: BodyMassFactor(1.5, schedule=InjectionSchedule(step=2)),
    "sensor": lambda: SensorNoise(0.0, 0.5, seed=0, schedule=InjectionSchedule(step=2)),
    "ar_observation": lambda: ARObservationNoise((0.95,), 0.1, seed=0, schedule=InjectionSchedule(step=2)),
    "ar_state": lambda: ARStateNoise((0.95,), 0.01, seed=0, schedule=InjectionSchedule(step=2)),
}
KINDS = list(MAKERS)
PHYSICS = {"physics", "ar_state"}  # bound to one MuJoCo env
CHANGED_DIMS = {"sensor": 1, "ar_observation": 4}  # observation dims (of 4) a sensor-like transform corrupts
base = functools.partial(make_env, "cartpole")


def zero_policy(td):
    return td.set("action", torch.zeros(*td.batch_size, 1))


def perturbed(kind):
    return TransformedEnv(base(), MAKERS[kind](), auto_unwrap=False)


@pytest.mark.parametrize("kind", KINDS)
def test_single_env_specs(kind):
    check_env_specs(perturbed(kind))


@pytest.mark.parametrize("kind", KINDS)
def test_serial_env_of_transformed(kind):
    env = SerialEnv(2, functools.partial(perturbed, kind))
    check_env_specs(env)
    assert env.rollout(3)["next", "ood_label"].shape == (2, 3, 1)


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_parallel_env_of_transformed(kind):
    env = ParallelEnv(2, functools.partial(perturbed, kind))
    try:
        check_env_specs(env)
    finally:
        env.close()


@pytest.mark.parametrize("kind", KINDS)
def test_transformed_serial_env(kind):
    if kind in PHYSICS:
        with pytest.raises(TypeError, match="inside each worker's env factory"):
            TransformedEnv(SerialEnv(2, base), MAKERS[kind]())
        return
    env = TransformedEnv(SerialEnv(2, base), MAKERS[kind]())
    check_env_specs(env)
    label = env.rollout(4, zero_policy)["next", "ood_label"][..., 0]
    assert label.tolist() == [[False, False, True, True]] * 2


@pytest.mark.parametrize("kind", sorted(PHYSICS))
def test_transformed_parallel_env_physics_is_a_clear_error(kind):
    env = ParallelEnv(2, base)
    try:
        with pytest.raises(TypeError, match="inside each worker's env factory"):
            TransformedEnv(env, MAKERS[kind]())
    finally:
        env.close(raise_if_closed=False)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["action", "sensor", "ar_observation"])
def test_transformed_parallel_env(kind):
    env = TransformedEnv(ParallelEnv(2, base), MAKERS[kind]())
    try:
        check_env_specs(env)
    finally:
        env.close(raise_if_closed=False)


@pytest.mark.parametrize("kind", KINDS)
def test_no_env(kind):
    t = MAKERS[kind]()
    td = TensorDict({"observation": torch.ones(3, 4), "action": torch.zeros(3, 1)}, [3])
    if kind in PHYSICS:
        with pytest.raises(RuntimeError, match="TransformedEnv over a GymEnv / DMControlEnv"):
            t._reset(td, td.clone())
        return
    t._reset(td, td.clone())
    for step in range(3):
        nxt = t._step(t.inv(td), TensorDict({"observation": torch.ones(3, 4)}, [3]))
        assert nxt["ood_label"].tolist() == [[step >= 2]] * 3
    if kind == "action":
        assert torch.allclose(t.inv(td)["action"], torch.full((3, 1), 0.2))
    else:
        assert (nxt["observation"] != 1).sum() == 3 * CHANGED_DIMS[kind]  # per row: a third of 4 dims, rounded, or all


@pytest.mark.parametrize("kind", KINDS)
def test_compose(kind):
    env = TransformedEnv(base(), Compose(StepCounter(), MAKERS[kind]()), auto_unwrap=False)
    check_env_specs(env)
    out = env.rollout(4, zero_policy)
    assert out["next", "ood_label"][:, 0].tolist() == [False, False, True, True]


@pytest.mark.parametrize("kind", KINDS)
def test_real_env_reset_then_step(kind):
    env = perturbed(kind)
    td = env.reset()
    assert td["ood_label"].tolist() == [False]
    labels = []
    for _ in range(3):
        td = env.step(td.set("action", torch.zeros(1)))
        labels.append(td["next", "ood_label"].item())
        td = td["next"]
    assert labels == [False, False, True]


@pytest.mark.parametrize("kind", KINDS)
def test_before_a_module_is_a_clear_error(kind):
    model = nn.Sequential(MAKERS[kind](), nn.Identity())
    with pytest.raises(NotImplementedError, match="acts during an environment step"):
        model(TensorDict({"observation": torch.zeros(2, 4), "action": torch.zeros(2, 1)}, [2]))


@pytest.mark.parametrize("kind", KINDS)
def test_replay_buffer_is_a_clear_error(kind):
    rb = ReplayBuffer(storage=LazyTensorStorage(10))
    rb.append_transform(MAKERS[kind]())
    data = TensorDict({"observation": torch.zeros(4, 4), "action": torch.zeros(4, 1)}, [4])
    if kind == "action":
        with pytest.raises(RuntimeError, match="replay buffer"):
            rb.extend(data)
        return
    rb.extend(data)
    with pytest.raises(NotImplementedError, match="acts during an environment step"):
        rb.sample(2)


@pytest.mark.parametrize("kind", KINDS)
def test_inverse(kind):
    env = perturbed(kind)
    td = env.reset().set("action", torch.full((1,), 2.9))
    out = env.transform.inv(td)
    if kind == "action":
        env.transform._clock.fill_(2)  # onset reached
        assert out["action"].item() == pytest.approx(2.9)  # before the onset: unchanged
        assert env.transform.inv(td)["action"].item() == pytest.approx(3.0)  # 3.1 clipped to the spec
    else:
        assert out is not td and torch.equal(out["action"], td["action"])  # no inverse: the input passes as is
