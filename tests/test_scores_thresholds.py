import math

import pytest
import torch

from torchrl_ood.scores import aggregate, mixture_nll, particle_bank, particle_errors, predictive_variance, pvalue_score
from torchrl_ood.thresholds import compute_threshold


def _brute_force_errors(mean, var, target, noise):
    particles = mean.unsqueeze(2) + var.sqrt().unsqueeze(2) * noise.unsqueeze(1)  # [B, N, K, D]
    return (particles - target.unsqueeze(0).unsqueeze(2)).square().mean(-1)  # [B, N, K]


def test_particle_errors_match_explicit_particles():
    g = torch.Generator().manual_seed(0)
    mean, var = torch.randn(3, 7, 5, generator=g), torch.rand(3, 7, 5, generator=g) + 0.1
    target, noise = torch.randn(7, 5, generator=g), torch.randn(3, 11, 5, generator=g)
    torch.testing.assert_close(particle_errors(mean, var, target, particle_bank(noise)),
                               _brute_force_errors(mean, var, target, noise), rtol=1e-5, atol=1e-5)


def test_particle_errors_never_negative_under_cancellation():
    mean = torch.full((1, 4, 3), 1e4)
    errors = particle_errors(mean, torch.full((1, 4, 3), 1e-8), torch.full((4, 3), 1e4),
                             particle_bank(torch.randn(1, 9, 3)))
    assert (errors >= 0).all()


@pytest.mark.parametrize("how,expected", [("min", 1.0), ("max", 4.0), ("mean", 2.5), ("median", 2.0)])
def test_aggregations(how, expected):
    errors = torch.tensor([[[4.0, 1.0]], [[3.0, 2.0]]])  # 2 members, 1 transition, 2 particles
    assert aggregate(errors, how).item() == pytest.approx(expected)


def test_quantile_aggregation_and_unknown():
    errors = torch.arange(101.0).reshape(1, 1, 101)
    assert aggregate(errors, "quantile", q=0.9).item() == pytest.approx(90.0)
    with pytest.raises(ValueError, match="valid: min"):
        aggregate(errors, "mode")


def test_mixture_nll_single_member_is_gaussian_nll():
    mean, var, target = torch.randn(1, 4, 3), torch.rand(1, 4, 3) + 0.5, torch.randn(4, 3)
    expected = -torch.distributions.Normal(mean[0], var[0].sqrt()).log_prob(target).sum(-1)
    torch.testing.assert_close(mixture_nll(mean, var, target), expected)


def test_pvalue_score_grows_and_stays_finite_far_out():
    mean, var = torch.zeros(2, 3, 1), torch.ones(2, 3, 1)
    scores = pvalue_score(mean, var, torch.tensor([[0.0], [3.0], [1000.0]]))
    assert scores[0] == pytest.approx(0.0, abs=1e-6)
    assert torch.isfinite(scores).all() and scores[0] < scores[1] < scores[2]


def test_predictive_variance_matches_particle_cloud():
    mean = torch.tensor([[[0.0]], [[2.0]]])  # two members, one transition, one dim
    var = torch.tensor([[[1.0]], [[1.0]]])
    assert predictive_variance(mean, var).item() == pytest.approx(1.0 + 1.0)


@pytest.mark.parametrize("rule,kw,expected", [("mean", {}, 7 / 3), ("max", {}, 4.0), ("k_max", {"k": 1.5}, 6.0),
                                               ("quantile", {"q": 0.5}, 2.0)])
def test_threshold_rules(rule, kw, expected):
    assert compute_threshold(torch.tensor([1.0, 2.0, 4.0]), rule, **kw) == pytest.approx(expected)


@pytest.mark.parametrize("scores,rule,match", [([], "max", "zero"), ([1.0, math.nan], "max", "NaN"),
                                               ([1.0], "median", "valid: mean"), ([1.0], "quantile", None)])
def test_threshold_bad_input(scores, rule, match):
    kwargs = {"q": 1.5} if match is None else {}
    with pytest.raises(ValueError, match=match or "q must be"):
        compute_threshold(torch.tensor(scores), rule, **kwargs)
