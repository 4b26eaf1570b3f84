"""Shared fixtures: tiny, fast detectors fitted on short InvertedPendulum-v5 rollouts (CPU, 1 thread)."""
import pytest
import torch
from torchrl.envs import GymEnv

torch.set_num_threads(1)


def pendulum_rollouts(episodes: int, steps: int = 60, seed: int = 0):
    """[episodes, steps] random-policy transitions of InvertedPendulum-v5 (no early stop)."""
    env = GymEnv("InvertedPendulum-v5")
    env.set_seed(seed)
    torch.manual_seed(seed)
    return torch.stack([env.rollout(steps, break_when_any_done=False) for _ in range(episodes)])


@pytest.fixture(scope="session")
def pendulum_data():
    return pendulum_rollouts(6)


@pytest.fixture(scope="session")
def fitted_pedm(pendulum_data):
    from torchrl_ood import PEDM

    detector = PEDM.fit(pendulum_data, hidden=(32, 32), max_epochs=15, patience=5, particles=50, progress=False)
    return detector.calibrate(pendulum_rollouts(2, seed=1), rule="max")
