"""End-to-end detection quality on real MuJoCo physics (slow: minutes; run with ``-m slow``)."""
import pytest
import torch

from torchrl_ood import PEDM
from torchrl_ood.envs import get_task, make_env
from torchrl_ood.evaluation import collect_episodes, detection_metrics, monitored_episodes, split_episodes


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["action_offset", "action_factor"])
def test_pedm_detects_strong_action_perturbation_on_halfcheetah(scenario):
    # Random actions: the check does not depend on a shipped policy. 20 nominal episodes, 100 epochs
    # (measured: AUROC 0.914 offset / 0.944 factor with the sampling score).
    torch.manual_seed(0)
    nominal = collect_episodes(make_env("halfcheetah", seed=0), None, 20)
    train, validation = split_episodes(nominal, 2)
    detector = PEDM.fit(train, max_epochs=100, progress=False, **get_task("halfcheetah").pedm_kwargs())
    detector.calibrate(validation, rule="max")
    runs = monitored_episodes("halfcheetah", scenario, "severe", detector, None, 5, seed=10)
    assert detection_metrics(runs)["auroc"] >= 0.9
