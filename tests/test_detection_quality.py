"""End-to-end detection quality on real MuJoCo physics: a fast guard in the default suite, and slow checks."""
import pytest
import torch

from torchrl_ood import PEDM
from torchrl_ood.envs import get_task, make_env
from torchrl_ood.evaluation import collect_episodes, detection_metrics, monitored_episodes, split_episodes
from torchrl_ood.trainers import load_policy


@pytest.fixture(scope="module")
def cartpole_pedm():
    """A small PEDM fitted on 6 nominal episodes (1,200 transitions) of the shipped InvertedPendulum-v5 policy,
    calibrated on 2 more: seconds on one thread."""
    torch.manual_seed(0)
    policy = load_policy("cartpole")
    nominal = collect_episodes(make_env("cartpole", seed=0), policy, 8)
    train, validation = split_episodes(nominal, 2)
    detector = PEDM.fit(train, hidden=(64, 64), max_epochs=150, particles=50, progress=False)
    return detector.calibrate(validation, rule="max"), policy


@pytest.mark.parametrize("scenario", ["action_factor", "body_mass"])
def test_pedm_detects_severe_perturbation_on_inverted_pendulum(cartpole_pedm, scenario):
    """A real env, the shipped policy and the suite's severe perturbations (an action fault; a physics fault
    through MuJoCo's model), monitored online: PEDM must rank the perturbed steps above the nominal ones and raise
    the alarm in every episode. Measured (2-core shared CPU, 1 thread): AUROC 0.998 (action factor) and 0.995
    (body mass), every episode detected; about 17 s for both, fit included.

    Mutations caught (each checked to fail this test): ``scores.particle_errors`` scoring every particle against
    the predicted mean instead of the observed next state (the score no longer depends on s'); ``PEDM._targets``
    without the ``- data.observation`` (the model is then compared with s' instead of s' - s); the
    ``"min"`` aggregation returning the maximum over particles.
    """
    detector, policy = cartpole_pedm
    runs = monitored_episodes("cartpole", scenario, "severe", detector, policy, 3, seed=10, injection=50)
    result = detection_metrics(runs)
    assert result["auroc"] >= 0.9, result
    assert result["detected_share"] == 1.0, result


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
