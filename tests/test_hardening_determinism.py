"""Determinism (issue 10): the same seed gives identical scores, labels, flags and benchmark metrics across two
runs, and SerialEnv and ParallelEnv (2 workers) give identical monitored rollouts for the same seeds.
"""
from functools import partial

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv

from conftest import pendulum_rollouts
from torchrl_ood import PEDM, OODTransform
from torchrl_ood.benchmark.config import BenchmarkConfig
from torchrl_ood.benchmark.protocol import run_benchmark
from torchrl_ood.benchmark.store import RunStore
from torchrl_ood.envs import make_env

SCENARIOS = ["force", "action_noise", "sensor_noise"]
MONITORED = [("next", "ood_score"), ("next", "ood_flag"), ("next", "ood_label"), ("next", "observation"), "action"]


def _policy():
    """A fixed linear controller, so the actions depend on the observations only."""
    weight = torch.tensor([[1.0, 4.0, 0.5, 0.5]])
    return TensorDictModule(lambda o: (o @ weight.T).clamp(-3, 3), in_keys=["observation"], out_keys=["action"])


def _fit(seed=0):
    data = pendulum_rollouts(4, seed=0)
    detector = PEDM.fit(data, hidden=(16, 16), max_epochs=4, particles=16, seed=seed, progress=False)
    return detector.calibrate(pendulum_rollouts(2, seed=1), rule="max")


@pytest.fixture(scope="module")
def detector():
    return _fit()


def test_same_seed_same_fit_and_scores():
    a, b = _fit(), _fit()
    data = pendulum_rollouts(2, seed=5)
    assert a.threshold_ == b.threshold_
    assert torch.equal(a.score(data), b.score(data))
    assert not torch.equal(a.score(data), _fit(seed=1).score(data))


def _monitored_rollout(detector, scenario, seed, steps=120, injection=10):
    env = make_env("cartpole", scenario, seed=seed, injection=injection).append_transform(OODTransform(detector))
    return env.rollout(steps, _policy(), break_when_any_done=False)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_same_seed_same_monitored_rollout(detector, scenario):
    first, second = (_monitored_rollout(detector, scenario, seed=7) for _ in range(2))
    for key in MONITORED:
        assert torch.equal(first[key], second[key]), key
    assert first["next", "ood_label"].any(), "the scenario never switched on: the test would prove nothing"


def _batched(cls, detector, scenario, seeds, inner: bool):
    """2 sub-envs, one seed each; the OOD transform inside each sub-env (``inner``) or over the batched env."""
    def factory(seed):
        env = make_env("cartpole", scenario, seed=seed)
        return env.append_transform(OODTransform(detector)) if inner else env

    kwargs = {"num_threads": 1} if cls is ParallelEnv else {}
    env = cls(len(seeds), [partial(factory, s) for s in seeds], **kwargs)
    return env if inner else TransformedEnv(env, OODTransform(detector))


@pytest.mark.parametrize("inner", [False, pytest.param(True, marks=pytest.mark.slow)],
                         ids=["transform-over-batch", "transform-in-workers"])
def test_serial_and_parallel_env_give_identical_monitored_rollouts(detector, inner):
    seeds = [21, 22]
    rollouts = []
    for cls in (SerialEnv, ParallelEnv):
        env = _batched(cls, detector, "force", seeds, inner)
        try:
            rollouts.append(env.rollout(150, _policy(), break_when_any_done=False))
        finally:
            env.close()
            torch.set_num_threads(1)  # torchrl's batched envs raise the thread count on close
    serial, parallel = rollouts
    for key in MONITORED:
        assert torch.equal(serial[key], parallel[key]), key
    assert serial["next", "done"].any(), "no sub-env reset mid-rollout: partial resets went untested"
    # and each sub-env equals the same seed run alone, up to its first reset: the env data bitwise, the scores to
    # float rounding (a batch of 2 and a batch of 1 go through differently blocked matmuls)
    alone = _monitored_rollout(detector, "force", seed=seeds[1], steps=150, injection=None)
    first_done = int(alone["next", "done"].squeeze(-1).nonzero()[0]) + 1 if alone["next", "done"].any() else 150
    for key in MONITORED:
        if key == ("next", "ood_score"):
            torch.testing.assert_close(serial[key][1, :first_done], alone[key][:first_done], rtol=1e-5, atol=1e-7)
        else:
            assert torch.equal(serial[key][1, :first_done], alone[key][:first_done]), key


def test_same_config_same_benchmark_metrics(tmp_path):
    config = BenchmarkConfig(tasks=["cartpole"], scenarios=["force", "sensor_noise"], severities=["severe"],
                             episodes=2, nominal_episodes=3, policy="random", detectors=["PEDM", "PEDM-mean"],
                             pedm={"hidden": [16], "max_epochs": 2, "particles": 8})
    runs = []
    for name in ("a", "b"):
        run_benchmark(config, tmp_path / name, progress=False)
        # wall times (keys ending in _s) are the only fields allowed to differ
        runs.append([{k: v for k, v in cell.items() if not k.endswith("_s")} for cell in RunStore(tmp_path / name).cells()])
    assert len(runs[0]) == 6
    assert runs[0] == runs[1]
