"""OODTransform, following TorchRL's transform test pattern (the eleven cases of DESIGN.md) plus safety cases."""
import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import Composite, LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import Compose, GymEnv, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_ood import NotFittedError, OODTransform, PEDM


def make_env():
    return GymEnv("InvertedPendulum-v5")


def transformed_env(detector):
    return TransformedEnv(make_env(), OODTransform(detector))


def assert_ood_entries(td):
    score, flag = td["next", "ood_score"], td["next", "ood_flag"]
    assert score.dtype == torch.float32 and flag.dtype == torch.bool
    assert score.shape == (*td.batch_size, 1) and flag.shape == (*td.batch_size, 1)


# ----------------------------------------------------------------------------- the eleven TorchRL cases
def test_single_env_specs(fitted_pedm):
    check_env_specs(TransformedEnv(make_env(), OODTransform(fitted_pedm)))


def test_serial_env_of_transformed(fitted_pedm):
    env = SerialEnv(2, lambda: TransformedEnv(make_env(), OODTransform(fitted_pedm)))
    check_env_specs(env)
    assert_ood_entries(env.rollout(5))


def test_parallel_env_of_transformed(fitted_pedm):
    env = ParallelEnv(2, functools.partial(transformed_env, fitted_pedm))
    try:
        check_env_specs(env)
        assert_ood_entries(env.rollout(5))
    finally:
        env.close()


def test_transformed_serial_env(fitted_pedm):
    env = TransformedEnv(SerialEnv(2, make_env), OODTransform(fitted_pedm))
    check_env_specs(env)
    assert_ood_entries(env.rollout(5))


def test_transformed_parallel_env(fitted_pedm):
    env = TransformedEnv(ParallelEnv(2, make_env), OODTransform(fitted_pedm))
    try:
        check_env_specs(env)
        td = env.rollout(5)
        assert_ood_entries(td)
        torch.testing.assert_close(td["next", "ood_score"].squeeze(-1), fitted_pedm.score(td))
    finally:
        env.close()


def test_no_env_offline_on_stored_rollout(fitted_pedm, pendulum_data):
    td = OODTransform(fitted_pedm)(pendulum_data.clone())
    assert_ood_entries(td)
    torch.testing.assert_close(td["next", "ood_score"].squeeze(-1), fitted_pedm.score(pendulum_data))


def test_inside_compose(fitted_pedm):
    env = TransformedEnv(make_env(), Compose(StepCounter(), OODTransform(fitted_pedm)))
    check_env_specs(env)
    assert_ood_entries(env.rollout(5))


def test_real_env_reset_and_step(fitted_pedm):
    env = TransformedEnv(make_env(), OODTransform(fitted_pedm))
    reset = env.reset()
    assert reset["ood_score"].item() == 0.0 and not reset["ood_flag"].item()
    step = env.rand_step(reset)
    assert_ood_entries(step.unsqueeze(0))
    expected = fitted_pedm.score(step.unsqueeze(0))
    torch.testing.assert_close(step["next", "ood_score"], expected)


def test_before_module_that_reads_the_flag(fitted_pedm):
    env = TransformedEnv(make_env(), OODTransform(fitted_pedm))
    seen = []

    def policy(flag, obs):
        seen.append(flag.clone())
        return torch.zeros(*obs.shape[:-1], 1)

    td = env.rollout(6, TensorDictModule(policy, in_keys=["ood_flag", "observation"], out_keys=["action"]))
    assert len(seen) == 6 and seen[0].dtype == torch.bool
    # step_mdp moved the flag of step t to the root of step t+1, where the policy read it.
    assert torch.equal(torch.stack(seen[1:]), td["next", "ood_flag"][:-1])


def test_with_replay_buffer(fitted_pedm, pendulum_data):
    rb = ReplayBuffer(storage=LazyTensorStorage(1000), batch_size=16, transform=OODTransform(fitted_pedm))
    rb.extend(pendulum_data.reshape(-1))
    sample = rb.sample()
    assert_ood_entries(sample)
    torch.testing.assert_close(sample["next", "ood_score"].squeeze(-1), fitted_pedm.score(sample))


def test_inverse_is_identity(fitted_pedm):
    t = OODTransform(fitted_pedm)
    td = TensorDict({"action": torch.ones(1)}, [])
    assert torch.equal(t.inv(td.clone())["action"], td["action"])


# ----------------------------------------------------------------------------- behaviour and safety
def test_online_scores_equal_offline_and_flags_follow_threshold(fitted_pedm):
    env = TransformedEnv(make_env(), OODTransform(fitted_pedm, threshold=0.0))
    td = env.rollout(20)
    torch.testing.assert_close(td["next", "ood_score"].squeeze(-1), fitted_pedm.score(td))
    assert torch.equal(td["next", "ood_flag"], td["next", "ood_score"] > 0.0)


def test_collector(fitted_pedm):
    env = TransformedEnv(make_env(), OODTransform(fitted_pedm))
    collector = Collector(env, None, frames_per_batch=10, total_frames=20)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    assert_ood_entries(batches[0])


def test_partial_reset_only_clears_reset_envs(fitted_pedm):
    env = TransformedEnv(SerialEnv(2, make_env), OODTransform(fitted_pedm, threshold=-1.0))
    td = env.reset()
    td = env.step(env.rand_action(td))
    root = td["next"].clone()
    assert root["ood_flag"].all()
    root["_reset"] = torch.tensor([[True], [False]])
    out = env.reset(root)
    assert out["ood_flag"].tolist() == [[False], [True]]
    assert out["ood_score"][0].item() == 0.0 and out["ood_score"][1] == root["ood_score"][1]


def test_non_finite_inputs_inside_a_rollout_are_flagged(fitted_pedm):
    t = OODTransform(fitted_pedm)
    td = TensorDict({"observation": torch.tensor([[0.0, 0, 0, 0], [float("nan"), 0, 0, 0]]),
                     "action": torch.zeros(2, 1)}, [2])
    nxt = TensorDict({"observation": torch.zeros(2, 4)}, [2])
    out = t._step(td, nxt)
    assert torch.isfinite(out["ood_score"][0]) and out["ood_score"][1].item() == float("inf")
    assert out["ood_flag"][1].item()


def test_fail_safe_and_raise(fitted_pedm, monkeypatch):
    """Catches: the fail-safe branch removed (the rollout crashes) or not flagging / not marking the step."""
    def boom(*args, **kwargs):
        raise RuntimeError("detector exploded")

    env = TransformedEnv(make_env(), OODTransform(fitted_pedm))
    monkeypatch.setattr(fitted_pedm, "step_scorer", lambda batch, backend="torch": boom)  # the per-step scorer fails
    with pytest.warns(UserWarning, match="fail-safe"):
        td = env.rollout(3)
    assert td["next", "ood_flag"].all() and torch.isinf(td["next", "ood_score"]).all()
    assert td["next", "ood_error"].all()
    assert "detector exploded" in env.transform.errors[0]
    strict = TransformedEnv(make_env(), OODTransform(fitted_pedm, fail_safe=False))
    with pytest.raises(RuntimeError, match="exploded"):
        strict.rollout(3)


def test_env_mismatch_is_a_clear_error(fitted_pedm):
    with pytest.raises(ValueError, match="observation dim 4.*shape \\[17\\]"):
        TransformedEnv(GymEnv("HalfCheetah-v5"), OODTransform(fitted_pedm)).observation_spec
    with pytest.raises(ValueError, match="no observation entry 'observation'.*'pixels'"):
        OODTransform(fitted_pedm).transform_observation_spec(Composite(pixels=Unbounded(shape=(3,))))


def test_unfitted_or_uncalibrated_detector_is_refused(pendulum_data):
    with pytest.raises(NotFittedError, match="fitted"):
        OODTransform(PEDM())
    det = PEDM.fit(pendulum_data, hidden=(8,), max_epochs=1, progress=False)
    with pytest.raises(NotFittedError, match="calibrate"):
        OODTransform(det)
    assert OODTransform(det, threshold=1.0).threshold == 1.0
    with pytest.raises(TypeError, match="OODDetector"):
        OODTransform(object())
